"""rtctrl.jit: the numba cache folder, and what happens when it cannot be used."""
from __future__ import annotations

import pytest

from rtctrl import jit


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


def test_a_kernel_may_not_call_a_kernel_of_another_module():
    """numba's cache checks only the caller's source file: a callee elsewhere could run stale; refused."""
    from rtctrl.model.dynamics import terms_kernel

    with pytest.raises(ValueError, match=r"kernel _scaled_hypot calls rtctrl\.model\.dynamics\.terms_kernel"):
        jit.compiled(_scaled_hypot, 3.0, 4.0, 2.0, calls=(terms_kernel,))
