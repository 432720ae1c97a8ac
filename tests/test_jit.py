"""rtctrl.jit: the numba cache folder, and what happens when it cannot be used."""
from __future__ import annotations

import pytest

from rtctrl import jit
from rtctrl.model.kinematics import solve_sym2


def _twice(x: float) -> float:
    return 2.0 * x


def test_an_unusable_cache_folder_warns_and_still_compiles(monkeypatch, tmp_path):
    """A cache folder that is a file (or unwritable): numba itself would silently compile at every
    start; compiled() says so once, compiles without caching, and records why."""
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(blocker / "numba"))
    with pytest.warns(RuntimeWarning, match=r"numba cache folder .*not-a-folder/numba is not usable"):
        fn = jit.compiled(_twice, 1.0)
    assert fn(3.0) == 6.0
    st = jit.STARTUP["_twice"]
    assert st["cache_problem"] and not st["cached"] and st["cache_dir"] == str(blocker / "numba")
    assert jit.compiled(_twice, 1.0) is fn                    # once per process


def _hypot(x: float, y: float) -> float:
    return (x * x + y * y) ** 0.5


def _scaled_hypot(x: float, y: float, s: float) -> float:
    return s * _hypot(x, y)


def test_a_kernel_calls_a_kernel_of_its_module_compiled(monkeypatch, tmp_path):
    """``calls``: the callee is compiled with the caller (numba would refuse a plain Python callee in
    nopython mode), the result is the interpreted one, and the Python functions stay untouched."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "numba"))
    fn = jit.compiled(_scaled_hypot, 3.0, 4.0, 2.0, calls=(_hypot,))
    assert fn(3.0, 4.0, 2.0) == _scaled_hypot(3.0, 4.0, 2.0) == 10.0
    assert fn.py_func.__globals__["_hypot"] is not _hypot           # the compiled view of the callee
    assert _scaled_hypot.__globals__["_hypot"] is _hypot            # the module is not changed
    assert any("_scaled_hypot" in p.name for p in (tmp_path / "numba").rglob("*.nbi"))   # cached


def _solve(a: float) -> float:
    x0, x1 = solve_sym2(a, 1.0, a, 1.0, 2.0)
    return x0 + x1


def _sum_of_hypots(x: float, y: float) -> float:
    return _scaled_hypot(x, y, 1.0) + _hypot(y, x)


def test_callees_of_callees_and_of_other_modules_are_compiled_with_it(monkeypatch, tmp_path):
    """A flat ``calls`` with a callee's own callee and a kernel of another module: every one compiled,
    the results the interpreted ones; cached in a folder named by the modules' sources."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "numba"))
    fn = jit.compiled(_sum_of_hypots, 3.0, 4.0, calls=(_scaled_hypot, _hypot))
    assert fn(3.0, 4.0) == _sum_of_hypots(3.0, 4.0) == 10.0
    assert jit.STARTUP["_sum_of_hypots"]["cache_dir"].startswith(str(tmp_path / "numba" / "calls-"))
    two = jit.compiled(_solve, 2.0, calls=(solve_sym2,))
    assert two(3.0) == _solve(3.0) == 0.75                    # (3 1; 1 3) x = (1, 2): x = (1/8, 5/8)
    with pytest.raises(ValueError, match="distinct names"):
        jit.compiled(_sum_of_hypots, 3.0, 4.0, calls=(_hypot, _hypot))


def test_a_changed_callee_anywhere_changes_the_cache_folder(tmp_path, monkeypatch):
    """numba checks only the caller's file: the digest folder covers every module involved, so editing
    a callee in another file cannot leave a stale compiled caller in use."""
    import importlib

    (tmp_path / "kern_a.py").write_text("def leaf(x):\n    return x + 1.0\n")
    (tmp_path / "kern_b.py").write_text("from kern_a import leaf\n\ndef top(x):\n    return 2.0 * leaf(x)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    a, b = importlib.import_module("kern_a"), importlib.import_module("kern_b")
    before = jit._calls_folder((b.top, a.leaf))
    assert jit._calls_folder((b.top, a.leaf)) == before
    (tmp_path / "kern_a.py").write_text("def leaf(x):\n    return x + 2.0\n")
    assert jit._calls_folder((b.top, a.leaf)) != before


def test_a_callee_name_taken_by_another_global_of_a_module_is_refused(tmp_path, monkeypatch):
    """The callees are bound by name into every callee module's globals: where that name already means
    something else there, binding it would change what that module's kernel calls; refused."""
    import importlib

    (tmp_path / "kern_c.py").write_text("def helper(x):\n    return 3.0 * x\n")
    (tmp_path / "kern_d.py").write_text("helper = 5.0\n\ndef leaf(x):\n    return x + helper\n")
    (tmp_path / "kern_e.py").write_text("from kern_c import helper\nfrom kern_d import leaf\n\n"
                                        "def top(x):\n    return leaf(x) + helper(x)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "numba"))
    c, d, e = (importlib.import_module(m) for m in ("kern_c", "kern_d", "kern_e"))
    with pytest.raises(ValueError, match=r"helper names something else in a module of its calls \(kern_d\)"):
        jit.compiled(e.top, 1.0, calls=(d.leaf, c.helper))


def _thrice_hypot(x: float, y: float) -> float:
    return 3.0 * _hypot(x, y)


def test_kernels_whose_sources_cannot_be_read_compile_without_cache(monkeypatch, tmp_path):
    """No source to digest (e.g. an install of .pyc files only): a warning, no cache, the kernel works."""
    def unreadable(kernels):
        raise FileNotFoundError(2, "No such file or directory")

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "numba"))
    monkeypatch.setattr(jit, "_calls_folder", unreadable)
    with pytest.warns(RuntimeWarning, match=r"kernel _thrice_hypot: the kernels' sources cannot be read"):
        fn = jit.compiled(_thrice_hypot, 3.0, 4.0, calls=(_hypot,))
    assert fn(3.0, 4.0) == 15.0
    assert jit.STARTUP["_thrice_hypot"]["cache_problem"].startswith("the kernels' sources cannot be read")
    assert not list((tmp_path / "numba").rglob("*_thrice_hypot*"))
