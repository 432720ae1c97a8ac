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
