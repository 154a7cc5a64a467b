"""meshloc.util.files: atomic writes (umask respected, never changed; nothing left behind) and hashes."""

from __future__ import annotations

import hashlib
import os
import stat
import subprocess
import sys

import numpy as np
import pytest

from meshloc.util import files as io_utils
from meshloc.util.files import (atomic_path, canonical_hash, save_npz_atomic, sha256_file, write_bytes_atomic,
                              write_text_atomic)


def test_atomic_write_never_touches_the_umask(tmp_path, monkeypatch):
    def no_umask(mask):  # process-wide: other threads would create files with a 0 umask meanwhile
        raise AssertionError("os.umask called")

    monkeypatch.setattr(os, "umask", no_umask)
    write_text_atomic(tmp_path / "a.txt", "x")
    assert (tmp_path / "a.txt").read_text() == "x"


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_permissions_follow_the_umask(tmp_path, umask):
    # in a child process: setting the umask here would affect the whole test run
    code = ("import os, sys; os.umask(int(sys.argv[2], 8)); from meshloc.util.files import write_bytes_atomic; "
            "write_bytes_atomic(sys.argv[1], b'data')")
    target = tmp_path / "f.bin"
    subprocess.run([sys.executable, "-c", code, str(target), oct(umask)[2:]], check=True)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask
    assert target.read_bytes() == b"data"


def test_failed_write_leaves_target_and_no_temp(tmp_path):
    target = tmp_path / "t.npy"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            assert tmp.parent == tmp_path and tmp.name.startswith(".t.npy.") and tmp.suffix == ".npy"
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.npy"]


def test_temp_names_are_unique_under_collisions(tmp_path, monkeypatch):
    tokens = iter(["aaaa", "aaaa", "bbbb"])
    monkeypatch.setattr(io_utils.secrets, "token_hex", lambda n: next(tokens))
    with atomic_path(tmp_path / "x.txt") as t1:
        with atomic_path(tmp_path / "y.txt") as t2:
            pass
        assert t1.name == ".x.txt.aaaa.tmp.txt" and t2.name == ".y.txt.aaaa.tmp.txt"
    tokens = iter(["cccc", "cccc", "dddd"])
    with atomic_path(tmp_path / "z.txt") as a, atomic_path(tmp_path / "z.txt") as b:
        assert a != b and b.name == ".z.txt.dddd.tmp.txt"  # O_EXCL refused the taken name
        a.write_text("a")
        b.write_text("b")
    assert (tmp_path / "z.txt").read_text() == "a"  # the outer one replaced it last


def test_npz_and_bytes(tmp_path):
    a, b = np.arange(6, dtype=np.float32).reshape(2, 3), np.array([1, 2], np.int64)
    save_npz_atomic(tmp_path / "state.npz", a=a, b=b)
    with np.load(tmp_path / "state.npz") as z:
        assert sorted(z.files) == ["a", "b"] and np.array_equal(z["a"], a) and z["b"].dtype == np.int64
    save_npz_atomic(tmp_path / "noext", a=a)
    assert (tmp_path / "noext").is_file() and not (tmp_path / "noext.npz").exists()
    write_bytes_atomic(tmp_path / "sub" / "b.bin", b"\x00\x01")
    assert (tmp_path / "sub" / "b.bin").read_bytes() == b"\x00\x01"


def test_hashes(tmp_path):
    data = os.urandom(3 * 1000 + 7)
    (tmp_path / "d").write_bytes(data)
    assert sha256_file(tmp_path / "d", block=1000) == hashlib.sha256(data).hexdigest()  # several blocks
    obj = {"b": [1, 2.5, None], "a": {"y": True, "x": tmp_path}}
    text = '{"a":{"x":"%s","y":true},"b":[1,2.5,null]}' % tmp_path
    assert canonical_hash(obj) == hashlib.sha256(text.encode()).hexdigest()
    assert canonical_hash({"a": 1, "b": 2}) == canonical_hash({"b": 2, "a": 1})


# ---------------------------------------------------------------------------- paths confined to a folder
def test_resolve_inside(tmp_path):
    from meshloc.errors import InputError
    from meshloc.util.paths import resolve_inside

    root = tmp_path / "ds"
    (root / "mesh").mkdir(parents=True)
    (tmp_path / "out.png").write_bytes(b"x")
    assert resolve_inside(root, "mesh/a.ply", "mesh file") == root / "mesh" / "a.ply"
    assert resolve_inside(root, "mesh/../b.ply", "mesh file") == root / "mesh/../b.ply"  # stays inside: kept as written
    assert resolve_inside(root, "../t.png", "texture", base=root / "mesh") == root / "mesh" / "../t.png"
    for rel, problem in (("../out.png", "resolves outside"), ("mesh/../../out.png", "resolves outside"),
                         (str(tmp_path / "out.png"), "is an absolute path"), ("C:\\data\\x.png", "is an absolute path"),
                         ("\\\\server\\share\\x.png", "is an absolute path")):
        with pytest.raises(InputError, match=f"^{root / 'dataset.json'}:3: texture .* {problem}"):
            resolve_inside(root, rel, "texture", source=root / "dataset.json", line=3)
        assert resolve_inside(root, rel, "texture", allow_outside=True) == root / rel  # the user's explicit consent
    os.symlink(tmp_path / "out.png", root / "link.png")
    with pytest.raises(InputError, match=r"resolves outside .*\(through a symlink\)"):
        resolve_inside(root, "link.png", "image")
    os.symlink(root / "mesh", root / "inner")  # a link that stays inside is fine
    assert resolve_inside(root, "inner/a.ply", "mesh file") == root / "inner" / "a.ply"
