"""``reachjax.util.safe_load``: npz input bounded in size and memory, lying headers refused."""

import re
import subprocess
import sys
import zipfile
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest

from reachjax.util import safe_load

WORKER = Path(__file__).resolve().parents[1] / "io_worker.py"


def _deflate_bomb(path: Path, chunks: int = 96, chunk: int = 16 << 20) -> int:
    """A valid ``.npz`` whose one float32 array of ``chunks * chunk`` zero bytes (1.6 GB by
    default) is stored as about 1.6 MB of deflate data; returns the inflated size."""
    import struct
    import zlib

    nbytes = chunks * chunk
    header = BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (nbytes // 4,)})
    head = header.getvalue()
    zeros = bytes(chunk)
    first, block = zlib.compressobj(9, zlib.DEFLATED, -15), zlib.compressobj(9, zlib.DEFLATED, -15)
    data = first.compress(head) + first.flush(zlib.Z_FULL_FLUSH)
    repeat = block.compress(zeros) + block.flush(zlib.Z_FULL_FLUSH)  # self-contained: can be repeated
    data += repeat * chunks + zlib.compressobj(9, zlib.DEFLATED, -15).flush()
    crc = zlib.crc32(head)
    for _ in range(chunks):
        crc = zlib.crc32(zeros, crc)
    name, size = b"states.npy", len(head) + nbytes
    local = struct.pack("<4s5H3L2H", b"PK\x03\x04", 20, 0, 8, 0, 33, crc, len(data), size, len(name), 0)
    central = struct.pack("<4s6H3L5H2L", b"PK\x01\x02", 20, 20, 0, 8, 0, 33, crc, len(data), size, len(name),
                          0, 0, 0, 0, 0, 0)
    end = struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, 1, 1, len(central) + len(name),
                      len(local) + len(name) + len(data), 0)
    path.write_bytes(local + name + data + central + name + end)
    return size


def test_an_npz_inflating_to_1_6_gb_is_refused_with_bounded_memory(tmp_path):
    bomb = tmp_path / "bomb.npz"
    size = _deflate_bomb(bomb)
    assert size > 1.6e9 and bomb.stat().st_size < 2e6
    out = subprocess.run([sys.executable, str(WORKER), "load", str(bomb)], capture_output=True, text=True,
                         timeout=60, check=True).stdout.splitlines()
    peak_mb = int(out[-1]) / 1024
    assert peak_mb < 300, f"loading peaked at {peak_mb:.0f} MB"
    assert out[0].startswith(f"refused: npz file {bomb} would inflate to {size:,} bytes"), out
    assert "limit 100-fold" in out[0]
    with pytest.raises(ValueError, match="refused before decompressing"):
        safe_load.load_npz(bomb, what="--states file")


def test_npz_size_limits_and_lying_headers(tmp_path):
    np.savez(tmp_path / "big.npz", states=np.ones((300_000, 3), np.float32))  # 3.6 MB, stored
    assert safe_load.load_npz(tmp_path / "big.npz")["states"].shape == (300_000, 3)
    with pytest.raises(ValueError, match=r"big.npz holds arrays of 3,600,\d+ bytes, beyond the limit of "
                                         r"1,000,000 bytes"):
        safe_load.load_npz(tmp_path / "big.npz", max_bytes=1_000_000)
    np.savez_compressed(tmp_path / "small.npz", flags=np.zeros(1_000_000, bool))  # 1000-fold, but only 1 MB
    assert safe_load.load_npz(tmp_path / "small.npz")["flags"].shape == (1_000_000,)
    lying = tmp_path / "lying.npz"  # a header claiming 4 GB in a member of a few bytes
    with zipfile.ZipFile(lying, "w") as zf:
        header = BytesIO()
        np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False,
                                                      "shape": (10 ** 9,)})
        zf.writestr("states.npy", header.getvalue() + b"\0" * 8)
    with pytest.raises(ValueError, match=r"lying.npz is not a readable .npz file \(array 'states' declares "
                                         r"shape \(1000000000,\) \(4,000,000,000 bytes\)"):
        safe_load.load_npz(lying)
    with zipfile.ZipFile(tmp_path / "other.npz", "w") as zf:
        zf.writestr("notes.txt", b"hello")
    with pytest.raises(ValueError, match=r"member 'notes.txt' is not a .npy array"):
        safe_load.load_npz(tmp_path / "other.npz")


def test_every_loader_of_npz_input_bounds_it(tmp_path):
    from reachjax.certificates.files import load_verification
    from reachjax.grid.solve import load_ground_truth
    from reachjax.search.pairwise import load_pairwise_brt
    from reachjax.training.refit import _load_labels

    bomb = tmp_path / "samples.npz"
    _deflate_bomb(bomb, chunks=2)  # 32 MiB of zeros in 33 KB
    schema1 = Path(__file__).resolve().parents[1] / "data" / "schema1" / "results.json"
    (tmp_path / "results.json").write_text(schema1.read_text())  # a valid results file beside the bomb
    loaders = {"--states file": lambda p: safe_load.load_states(p, 3), "ground-truth file": load_ground_truth,
               "pairwise BRT file": load_pairwise_brt, "cost labels file": lambda p: _load_labels(p, {}),
               "samples file": lambda p: load_verification(p.parent)}
    for what, load in loaders.items():
        with pytest.raises(ValueError, match=f"{what} {re.escape(str(bomb))} would inflate to 33,554,560 bytes"):
            load(bomb)
