"""Numba caches go stale across files (numba keys a kernel on its own file only): the DEM
package clears its caches whenever any of its sources changes (meltcast.dem)."""

import hashlib

from meltcast.dem import _clear_stale_kernel_caches


def test_a_change_to_any_source_clears_every_cached_kernel_once(tmp_path):
    pkg = tmp_path / "dem"
    cache = pkg / "__pycache__"
    cache.mkdir(parents=True)
    (pkg / "kernels.py").write_text("def run_steps(): pass\n")
    (pkg / "neighbours.py").write_text("def build(): return 1\n")
    user = tmp_path / "numba-cache"
    sub = user / f"dem_{hashlib.sha1(str(pkg).encode()).hexdigest()}"
    sub.mkdir(parents=True)
    other = user / "other_0123"  # another package's caches in a shared NUMBA_CACHE_DIR
    other.mkdir()
    for d in (cache, sub, other):
        (d / "kernels.run_steps-1.py311.nbi").write_text("index")
        (d / "kernels.run_steps-1.py311.1.nbc").write_text("code")
    (cache / "kernels.cpython-311.pyc").write_text("bytecode")

    # first sight: no stamp, so nothing cached can be trusted
    assert set(_clear_stale_kernel_caches(pkg, user)) == {cache, sub}
    assert not list(cache.glob("*.nb[ic]")) and not list(sub.glob("*.nb[ic]"))
    assert len(list(other.glob("*.nb[ic]"))) == 2 and (cache / "kernels.cpython-311.pyc").exists()

    # unchanged sources: caches written since are kept
    (cache / "kernels.run_steps-1.py311.nbi").write_text("index")
    assert _clear_stale_kernel_caches(pkg, user) == []
    assert (cache / "kernels.run_steps-1.py311.nbi").exists()

    # a change to the *called* file, not the kernel's own: cleared again
    (pkg / "neighbours.py").write_text("def build(): return 2\n")
    assert cache in _clear_stale_kernel_caches(pkg, user)
    assert not (cache / "kernels.run_steps-1.py311.nbi").exists()
