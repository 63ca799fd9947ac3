"""Atomic writers: whole files or nothing, usual permissions, strict JSON."""

import json
import os

import numpy as np
import pytest

from reachjax import io


def test_atomic_json_is_strict_and_readable_by_others(tmp_path):
    old = os.umask(0o022)
    try:
        path = io.atomic_write_json(tmp_path / "sub" / "r.json", {"a": np.float32(1.5), "b": float("nan"),
                                                                  "c": (1, np.int64(2))})
    finally:
        os.umask(old)
    assert json.loads(path.read_text()) == {"a": 1.5, "b": None, "c": [1, 2]}
    assert path.stat().st_mode & 0o777 == 0o644


def test_failed_write_leaves_old_file_and_no_temporary(tmp_path):
    path = io.atomic_write_bytes(tmp_path / "x.bin", b"old")

    def boom(f):
        f.write(b"partial")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        io._atomic_write(path, boom)
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["x.bin"]
