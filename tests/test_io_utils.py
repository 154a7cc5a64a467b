"""meshloc.util.files: atomic writes (umask respected, never changed; nothing left behind) and hashes."""

from __future__ import annotations

import hashlib
import os
import stat
import subprocess
import sys
from pathlib import Path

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


def test_durable_writes_sync_the_file_before_the_rename_and_the_folder_after(tmp_path, monkeypatch):
    target = tmp_path / "m.json"
    target.write_text("old")
    seen = []
    monkeypatch.setattr(io_utils, "fsync_file", lambda p: seen.append(("file", Path(p).name, target.read_text())))
    monkeypatch.setattr(io_utils, "fsync_dir", lambda p: seen.append(("dir", Path(p), target.read_text())))
    io_utils.write_json_atomic(target, {"a": 1})
    assert [(k, v) for k, _, v in seen] == [("file", "old"), ("dir", '{\n  "a": 1\n}\n')]
    assert seen[0][1].startswith(".m.json.") and seen[1][1] == tmp_path  # the temporary file, then its folder
    seen.clear()
    write_text_atomic(target, "x")  # plain atomic writes (renders, chunks) are not synced
    assert seen == []


def test_fsync_tree_syncs_every_file_and_folder_but_the_skipped(tmp_path, monkeypatch):
    for rel in ("a.npy", "d/b.json", "d/e/c.bin", "work/x.npz", ".lock"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"1")
    files, dirs = [], []
    monkeypatch.setattr(io_utils, "fsync_file", lambda p: files.append(Path(p).relative_to(tmp_path).as_posix()))
    monkeypatch.setattr(io_utils, "fsync_dir", lambda p: dirs.append(Path(p).relative_to(tmp_path).as_posix()))
    io_utils.fsync_tree(tmp_path, skip=("work", ".lock"))
    assert sorted(files) == ["a.npy", "d/b.json", "d/e/c.bin"] and sorted(dirs) == [".", "d", "d/e"]


def test_fsync_helpers_run(tmp_path):
    (tmp_path / "f").write_bytes(b"x")
    io_utils.fsync_file(tmp_path / "f")
    io_utils.fsync_dir(tmp_path)


def test_tree_fingerprint_covers_names_and_contents(tmp_path):
    (tmp_path / "a" / "s").mkdir(parents=True)
    (tmp_path / "a" / "x").write_bytes(b"1")
    (tmp_path / "a" / "s" / "y").write_bytes(b"2")
    fp = io_utils.tree_fingerprint(tmp_path / "a")
    (tmp_path / "a" / "s" / "y").write_bytes(b"3")
    assert io_utils.tree_fingerprint(tmp_path / "a") != fp
    (tmp_path / "a" / "s" / "y").write_bytes(b"2")
    assert io_utils.tree_fingerprint(tmp_path / "a") == fp
    (tmp_path / "a" / "s" / "y").rename(tmp_path / "a" / "s" / "z")
    assert io_utils.tree_fingerprint(tmp_path / "a") != fp


# ---------------------------------------------------------------------------- the folder lock
def test_folder_lock_is_exclusive_and_released(tmp_path):
    import json

    from meshloc.errors import InputError
    from meshloc.util.lock import LOCK_FILE, folder_lock

    with folder_lock(tmp_path, "map build") as path:
        held = json.loads(path.read_text())
        assert path == tmp_path / LOCK_FILE and held["pid"] == os.getpid() and set(held) >= {"host", "started"}
        with pytest.raises(InputError, match=f"^{tmp_path}: another map build is writing into this folder: pid "):
            with folder_lock(tmp_path):
                pass
        assert json.loads(path.read_text()) == held  # the refused one left the holder's lock alone
    assert not path.exists()
    with pytest.raises(KeyboardInterrupt):
        with folder_lock(tmp_path):
            raise KeyboardInterrupt
    assert not path.exists()


def test_taking_over_a_stale_lock_never_removes_a_fresh_one(tmp_path):
    """Two processes found the same stale lock; the first took it over: the second's take-over must
    put the first one's fresh lock back."""
    import json

    from meshloc.util.lock import LOCK_FILE, _break

    path = tmp_path / LOCK_FILE
    fresh = {"pid": os.getpid(), "host": "h", "token": "new"}
    path.write_text(json.dumps(fresh))
    _break(path, {"pid": 1, "host": "h", "token": "old"})
    assert json.loads(path.read_text()) == fresh and sorted(p.name for p in tmp_path.iterdir()) == [LOCK_FILE]
    path.write_text(json.dumps({"pid": 1, "host": "h", "token": "old"}))
    _break(path, {"pid": 1, "host": "h", "token": "old"})
    assert not path.exists()
