"""Tests for reachjax.value.deepreach_io: torch-free, code-free loading of DeepReach checkpoints."""

from __future__ import annotations

import collections
import io
import itertools
import json
import pickle
import struct
import sys
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest

from reachjax.value.deepreach_io import (
    CheckpointError,
    load_deepreach_params,
    load_state_dict,
    siren_params_from_state_dict,
)
from reachjax.zoo import pretrained_dir, pretrained_path

CHECKPOINTS = {  # name -> (state dim, storage key of net.net.4.0.bias)
    "multivehicle_avoid.pth": (9, "9"),
    "dubins3d_expert_avoid.pth": (3, "9"),
    "dubins3d_poor_avoid.pth": (3, "9"),
    "dubins3d_expert_reach.pth": (3, "93573584"),
}


def ckpt(name: str) -> Path:
    """A shipped checkpoint (package data) by file name."""
    return pretrained_path(name.removesuffix(".pth"))


# ---------------------------------------------------------------- shipped checkpoints


@pytest.mark.parametrize("name", sorted(CHECKPOINTS))
def test_shipped_checkpoint_layout(name):
    state_dim, bias_key = CHECKPOINTS[name]
    sd = load_state_dict(ckpt(name))
    assert sorted(sd) == sorted(f"net.net.{i}.0.{p}" for i in range(5) for p in ("weight", "bias"))
    for v in sd.values():
        assert v.dtype == np.float32 and v.flags.c_contiguous and np.all(np.isfinite(v))
    assert sd["net.net.0.0.weight"].shape == (512, 1 + state_dim)
    assert sd["net.net.4.0.weight"].shape == (1, 512)

    params = load_deepreach_params(ckpt(name), in_features=1 + state_dim)["params"]
    assert sorted(params) == [f"dense_{i}" for i in range(5)]
    shapes = [(params[f"dense_{i}"]["kernel"].shape, params[f"dense_{i}"]["bias"].shape) for i in range(5)]
    assert shapes == [((1 + state_dim, 512), (512,))] + [((512, 512), (512,))] * 3 + [((512, 1), (1,))]
    for i in range(5):
        layer = params[f"dense_{i}"]
        assert layer["kernel"].dtype == np.float32 and layer["bias"].dtype == np.float32
        np.testing.assert_array_equal(layer["kernel"], sd[f"net.net.{i}.0.weight"].T)

    # Independent read: the output bias is one little-endian float32 in its own storage file.
    with zipfile.ZipFile(ckpt(name)) as z:
        raw = z.read(f"archive/data/{bias_key}")
    assert len(raw) == 4
    assert sd["net.net.4.0.bias"].tolist() == [struct.unpack("<f", raw)[0]]


def test_first_layer_weight_matches_raw_storage():
    with zipfile.ZipFile(ckpt("multivehicle_avoid.pth")) as z:
        raw = np.frombuffer(z.read("archive/data/0"), dtype="<f4")
    w = load_state_dict(ckpt("multivehicle_avoid.pth"))["net.net.0.0.weight"]
    np.testing.assert_array_equal(w, raw.reshape(512, 10))  # stride (10, 1), row-major


def _siren(params, x):
    h, n = x, len(params["params"])
    for i in range(n):
        layer = params["params"][f"dense_{i}"]
        h = h @ layer["kernel"] + layer["bias"]
        h = np.sin(30.0 * h) if i < n - 1 else h
    return h[:, 0]


@pytest.mark.parametrize("name", ["dubins3d_expert_avoid.pth", "multivehicle_avoid.pth"])
def test_value_at_t0_matches_boundary(name):
    """At t = 0 a trained DeepReach net reproduces l(x); a kernel-orientation bug would not."""
    cfg = json.loads((pretrained_dir() / "settings.json").read_text())[name]
    n = len(cfg["state_mean"])
    x = np.random.default_rng(0).uniform(-1.0, 1.0, (256, n))
    x[:, 2 if n == 3 else 6:] *= np.pi
    pos = x[:, :2 * (1 if n == 3 else 3)].reshape(len(x), -1, 2)
    if n == 3:
        l = np.linalg.norm(pos[:, 0], axis=1) - cfg["goal_radius"]
    else:
        d = [np.linalg.norm(pos[:, i] - pos[:, j], axis=1) for i, j in ((0, 1), (0, 2), (1, 2))]
        l = np.min(d, axis=0) - cfg["collision_radius"]
    inp = np.concatenate([np.zeros((len(x), 1)), (x - cfg["state_mean"]) / cfg["state_var"]], axis=1)
    out = _siren(load_deepreach_params(ckpt(name), in_features=1 + n), inp.astype(np.float32))
    value = out * cfg["value_var"] / cfg["value_normto"] + cfg["value_mean"]
    assert np.mean(np.abs(value - l)) < 0.03


def test_in_features_mismatch_names_both_counts():
    with pytest.raises(CheckpointError) as info:
        load_deepreach_params(ckpt("multivehicle_avoid.pth"), in_features=4)
    msg = str(info.value)
    assert "10" in msg and "4" in msg and "multivehicle_avoid.pth" in msg


# ---------------------------------------------------------------- synthetic checkpoints

def _fake_torch(monkeypatch):
    """Stand-in ``torch`` / ``torch._utils`` modules, present only while a test pickles."""
    torch, utils = types.ModuleType("torch"), types.ModuleType("torch._utils")
    for n in ("FloatStorage", "DoubleStorage", "HalfStorage", "BFloat16Storage", "LongStorage"):
        setattr(torch, n, type(n, (), {"__module__": "torch"}))

    def _rebuild_tensor_v2(*args):
        raise AssertionError("never called")

    def _rebuild_parameter(*args):
        raise AssertionError("never called")

    for fn in (_rebuild_tensor_v2, _rebuild_parameter):
        fn.__module__, fn.__qualname__ = "torch._utils", fn.__name__
        setattr(utils, fn.__name__, fn)
    torch._utils = utils
    monkeypatch.setitem(sys.modules, "torch", torch)
    monkeypatch.setitem(sys.modules, "torch._utils", utils)
    return torch, utils


class _Store:
    def __init__(self, key, kind, numel):
        self.key, self.kind, self.numel = key, kind, numel


class _Tensor:
    def __init__(self, utils, store, offset, size, stride, parameter=False):
        self.args = (store, offset, size, stride, False, collections.OrderedDict())
        self.utils, self.parameter = utils, parameter

    def __reduce__(self):
        t = (self.utils._rebuild_tensor_v2, self.args)
        return (self.utils._rebuild_parameter, (_Reduced(t), True, collections.OrderedDict())) if self.parameter else t


class _Reduced:
    def __init__(self, t):
        self.t = t

    def __reduce__(self):
        return self.t


class _Pickler(pickle.Pickler):
    def __init__(self, f, torch):
        super().__init__(f, protocol=2)
        self.torch = torch

    def persistent_id(self, obj):
        if isinstance(obj, _Store):
            return ("storage", getattr(self.torch, obj.kind), obj.key, "cpu", obj.numel)
        return None


def _write_zip(path, records):
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        for name, data in records.items():
            z.writestr(name, data)
    return path


def _synthetic(tmp_path, monkeypatch, tensors, storages, prefix="my_model"):
    """tensors: {name: (key, kind, numel, offset, size, stride, is_parameter)}; storages: {key: bytes}."""
    torch, utils = _fake_torch(monkeypatch)
    sd = collections.OrderedDict()
    for name, (key, kind, numel, offset, size, stride, param) in tensors.items():
        sd[name] = _Tensor(utils, _Store(key, kind, numel), offset, size, stride, param)
    sd._metadata = collections.OrderedDict([("", {"version": 1})])  # pickled as BUILD, like torch
    buf = io.BytesIO()
    _Pickler(buf, torch).dump(sd)
    monkeypatch.delitem(sys.modules, "torch")
    monkeypatch.delitem(sys.modules, "torch._utils")
    records = {f"{prefix}/data.pkl": buf.getvalue(), f"{prefix}/version": b"3\n"}
    records.update({f"{prefix}/data/{k}": v for k, v in storages.items()})
    return _write_zip(tmp_path / "synthetic.pth", records)


def test_synthetic_strided_tensors(tmp_path, monkeypatch):
    base = np.arange(40, dtype="<f4") * 0.5 - 3.0
    doubles = np.linspace(-1.0, 1.0, 7, dtype="<f8")
    path = _synthetic(tmp_path, monkeypatch, {
        "transposed": ("0", "FloatStorage", 40, 3, (4, 5), (1, 6), False),    # non-contiguous, offset 3
        "rows": ("0", "FloatStorage", 40, 8, (3, 2), (10, 3), True),          # Parameter, strided rows
        "scalar": ("0", "FloatStorage", 40, 39, (), (), False),
        "empty": ("0", "FloatStorage", 40, 0, (0, 3), (3, 1), False),
        "double": ("1", "DoubleStorage", 7, 1, (3,), (2,), False),
        "half": ("2", "HalfStorage", 4, 0, (2, 2), (2, 1), False),
        "bf16": ("3", "BFloat16Storage", 3, 0, (3,), (1,), False),
        "long": ("4", "LongStorage", 2, 0, (2,), (1,), False),
    }, {"0": base.tobytes(), "1": doubles.tobytes(), "2": np.array([1, -2, 0.5, 8], "<f2").tobytes(),
        "3": np.array([0x3F80, 0xC020, 0x0000], "<u2").tobytes(), "4": np.array([-3, 2**40], "<i8").tobytes()})
    sd = load_state_dict(path)
    assert list(sd) == ["transposed", "rows", "scalar", "empty", "double", "half", "bf16", "long"]
    expect = np.array([[base[3 + i + 6 * j] for j in range(5)] for i in range(4)], dtype=np.float32)
    np.testing.assert_array_equal(sd["transposed"], expect)
    assert sd["transposed"].flags.c_contiguous and sd["transposed"].dtype == np.float32
    np.testing.assert_array_equal(sd["rows"], base[[[8, 11], [18, 21], [28, 31]]])
    assert sd["scalar"].shape == () and sd["scalar"] == base[39]
    assert sd["empty"].shape == (0, 3)
    np.testing.assert_array_equal(sd["double"], doubles[[1, 3, 5]])
    assert sd["double"].dtype == np.float64
    np.testing.assert_array_equal(sd["half"], [[1, -2], [0.5, 8]])
    assert sd["bf16"].dtype == np.float32 and sd["bf16"].tolist() == [1.0, -2.5, 0.0]
    assert sd["long"].dtype == np.int64 and sd["long"].tolist() == [-3, 2**40]


def test_synthetic_random_strides(tmp_path, monkeypatch):
    """Random offsets/sizes/strides (including 0 strides and overlap) against explicit index arithmetic."""
    rng = np.random.default_rng(7)
    base = rng.normal(size=500).astype("<f4")
    cases = {}
    for k in range(40):
        ndim = int(rng.integers(1, 4))
        size = tuple(int(v) for v in rng.integers(1, 5, ndim))
        stride = tuple(int(v) for v in rng.integers(0, 12, ndim))
        offset = int(rng.integers(0, 500 - sum((n - 1) * st for n, st in zip(size, stride, strict=True))))
        cases[f"t{k}"] = ("0", "FloatStorage", 500, offset, size, stride, bool(k % 2))
    sd = load_state_dict(_synthetic(tmp_path, monkeypatch, cases, {"0": base.tobytes()}))
    for name, (_, _, _, offset, size, stride, _) in cases.items():
        index = offset + sum(np.arange(n).reshape((-1,) + (1,) * (len(size) - d - 1)) * st
                             for d, (n, st) in enumerate(zip(size, stride, strict=True)))
        np.testing.assert_array_equal(sd[name], base[index], err_msg=f"{name}: {cases[name]}")
        assert sd[name].flags.c_contiguous


def test_storage_too_short(tmp_path, monkeypatch):
    path = _synthetic(tmp_path, monkeypatch, {"w": ("0", "FloatStorage", 16, 0, (4, 4), (4, 1), False)},
                      {"0": np.zeros(15, "<f4").tobytes()})
    with pytest.raises(CheckpointError, match=r"synthetic\.pth.*storage .* holds 60 bytes.*needs 64"):
        load_state_dict(path)


def test_tensor_past_end_of_storage(tmp_path, monkeypatch):
    path = _synthetic(tmp_path, monkeypatch, {"w": ("0", "FloatStorage", 16, 1, (4, 4), (4, 1), False)},
                      {"0": np.zeros(16, "<f4").tobytes()})
    with pytest.raises(CheckpointError, match="past the end"):
        load_state_dict(path)


def test_missing_storage_record(tmp_path, monkeypatch):
    path = _synthetic(tmp_path, monkeypatch, {"w": ("7", "FloatStorage", 4, 0, (4,), (1,), False)}, {})
    with pytest.raises(CheckpointError, match="missing"):
        load_state_dict(path)


# ---------------------------------------------------------------- hostile and broken files

def _op_str(s: str) -> bytes:
    b = s.encode()
    return b"X" + struct.pack("<I", len(b)) + b


def _malicious(module: str, name: str, arg, *, stack_global=False) -> bytes:
    """Pickle calling ``module.name(arg)``; a list ``arg`` is pickled as a list of strings."""
    glob = (b"\x80\x04" + _op_str(module) + _op_str(name) + b"\x93") if stack_global \
        else (b"\x80\x02c" + module.encode() + b"\n" + name.encode() + b"\n")
    arg_op = (b"](" + b"".join(map(_op_str, arg)) + b"e") if isinstance(arg, list) else _op_str(arg)
    return glob + arg_op + b"\x85R."


@pytest.mark.parametrize("module,name,stack_global", [
    ("os", "system", False), ("posix", "system", False), ("builtins", "eval", False),
    ("subprocess", "Popen", False), ("os", "system", True)])
def test_malicious_global_refused_and_not_run(tmp_path, module, name, stack_global):
    marker = tmp_path / "pwned"
    arg = {"eval": f"open({str(marker)!r}, 'w').close()", "Popen": ["touch", str(marker)]}.get(
        name, f"touch '{marker}'")
    payload = _malicious(module, name, arg, stack_global=stack_global)
    path = _write_zip(tmp_path / "evil.pth", {"archive/data.pkl": payload, "archive/version": b"3\n"})
    with pytest.raises(CheckpointError, match=f"evil.pth: refuses global {module}.{name}"):
        load_state_dict(path)
    assert not marker.exists()


def test_malicious_payload_is_live(tmp_path):
    """Control for the test above: the eval payload really does run under a plain unpickler."""
    marker = tmp_path / "live"
    pickle.loads(_malicious("builtins", "eval", f"open({str(marker)!r}, 'w').close()"))
    assert marker.exists()


def test_build_on_stand_in_refused(tmp_path):
    """BUILD must not mutate the loader's shared stand-ins (here: torch.FloatStorage's dtype)."""
    payload = b"\x80\x02ctorch\nFloatStorage\n}" + _op_str("dtype") + _op_str("f8") + b"sb."
    path = _write_zip(tmp_path / "build.pth", {"archive/data.pkl": payload})
    with pytest.raises(CheckpointError, match="refuses to BUILD"):
        load_state_dict(path)
    assert load_state_dict(ckpt("dubins3d_expert_avoid.pth"))["net.net.4.0.bias"].dtype == np.float32


@pytest.mark.parametrize("payload", [
    b"\x80\x02" + _op_str("not a tuple") + b"Q.",                       # bad persistent id
    b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n(" + _op_str("x") + b"K\x00))\x89tR.",  # not a storage
    b"\x80\x02}" + _op_str("w") + b"K\x01s.",                           # value is not a tensor
    b"\x80\x02ccollections\nOrderedDict\n)R",                            # truncated pickle
])
def test_malformed_pickles(tmp_path, payload):
    path = _write_zip(tmp_path / "bad.pth", {"archive/data.pkl": payload})
    with pytest.raises(CheckpointError, match=r"bad\.pth"):
        load_state_dict(path)


def test_truncated_checkpoint(tmp_path):
    data = ckpt("dubins3d_expert_avoid.pth").read_bytes()
    path = tmp_path / "half.pth"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a PyTorch zip checkpoint"):
        load_state_dict(path)


def test_not_a_zip(tmp_path):
    path = tmp_path / "text.pth"
    path.write_text("hello, I am not a checkpoint\n")
    with pytest.raises(CheckpointError, match=r"text\.pth.*not a PyTorch zip checkpoint"):
        load_state_dict(path)


def test_zip_without_data_pkl(tmp_path):
    path = _write_zip(tmp_path / "nopkl.pth", {"archive/version": b"3\n", "archive/data/0": b"\0" * 4})
    with pytest.raises(CheckpointError, match=r"data\.pkl"):
        load_state_dict(path)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope\.pth"):
        load_state_dict(tmp_path / "nope.pth")


# ---------------------------------------------------------------- state dict -> flax tree

def _net(sizes, prefix="net.net."):
    rng = np.random.default_rng(1)
    sd = {}
    for i, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
        sd[f"{prefix}{i}.0.weight"] = rng.normal(size=(n_out, n_in)).astype(np.float32)
        sd[f"{prefix}{i}.0.bias"] = rng.normal(size=(n_out,)).astype(np.float32)
    return sd


def test_mapping_transposes_and_ignores_foreign_keys():
    sd = _net([3, 8, 8, 1])
    sd["optimizer_step"] = np.array(5)
    params = siren_params_from_state_dict(sd, in_features=3)["params"]
    assert sorted(params) == ["dense_0", "dense_1", "dense_2"]
    for i in range(3):
        np.testing.assert_array_equal(params[f"dense_{i}"]["kernel"], sd[f"net.net.{i}.0.weight"].T)
        np.testing.assert_array_equal(params[f"dense_{i}"]["bias"], sd[f"net.net.{i}.0.bias"])
    prefix_free = siren_params_from_state_dict(_net([3, 8, 8, 1], prefix="net."))["params"]
    np.testing.assert_array_equal(prefix_free["dense_1"]["kernel"], params["dense_1"]["kernel"])


def test_broken_chain():
    sd = _net([3, 8, 8, 1])
    sd["net.net.1.0.weight"] = np.zeros((8, 7), np.float32)
    with pytest.raises(CheckpointError, match="layer 1 expects 7 inputs but layer 0 gives 8"):
        siren_params_from_state_dict(sd)


@pytest.mark.parametrize("edit,match", [
    (lambda sd: sd.pop("net.net.1.0.weight"), "layer 1 is missing"),
    (lambda sd: sd.pop("net.net.2.0.bias"), "layer 2 is missing"),
    (lambda sd: [sd.pop(k) for k in ("net.net.1.0.weight", "net.net.1.0.bias")], "layer 1 is missing"),
    (lambda sd: sd.update({"net.net.2.0.weight": np.zeros((2, 8), np.float32),
                           "net.net.2.0.bias": np.zeros(2, np.float32)}), "gives 2 outputs"),
    (lambda sd: sd.update({"net.net.0.0.bias": np.zeros(7, np.float32)}), "not \\(out, in\\)"),
    (lambda sd: sd.update({"net.net.0.1.weight": np.zeros(3, np.float32)}), "unexpected network tensor"),
    (lambda sd: sd["net.net.1.0.bias"].__setitem__(0, np.nan), "non-finite"),
    (lambda sd: [sd.pop(k) for k in list(sd)], "no SIREN layers"),
])
def test_bad_state_dicts(edit, match):
    sd = _net([3, 8, 8, 1])
    edit(sd)
    with pytest.raises(CheckpointError, match=match):
        siren_params_from_state_dict(sd)


def test_in_features_message():
    with pytest.raises(CheckpointError, match=r"expects 10 inputs \(1 time \+ 9 state\), system needs 4"):
        siren_params_from_state_dict(_net([10, 8, 1]), in_features=4)


def test_stride_zero_tensors_are_refused_with_bounded_memory(tmp_path, monkeypatch):
    """A ~1 KB file of stride-0 views of one element used to expand to gigabytes."""
    import subprocess
    import textwrap

    huge = {f"t{i}": ("0", "FloatStorage", 1, 0, (20_000, 20_000), (0, 0), False) for i in range(60)}
    path = _synthetic(tmp_path, monkeypatch, huge, {"0": np.zeros(1, "<f4").tobytes()})
    assert path.stat().st_size < 5_000
    # the rise of the loading process's peak resident memory (VmHWM, per address space, so
    # unlike ru_maxrss it does not inherit the forking test process's memory) over its memory
    # once the package is imported
    probe = textwrap.dedent(f"""
        def status(key):
            return int([line for line in open("/proc/self/status") if line.startswith(key)][0].split()[1])
        from reachjax.value.deepreach_io import CheckpointError, load_state_dict
        before = status("VmRSS:")
        try:
            load_state_dict({str(path)!r})
        except CheckpointError as err:
            print("refused:", err)
        print("peak_mb", (status("VmHWM:") - before) / 1024)
    """)
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120).stdout
    assert "refused:" in out and "tensors claim more elements than the checkpoint's storages hold" in out, out
    peak = float(out.split("peak_mb")[1])
    assert peak < 200, f"peak memory {peak:.0f} MB"


def test_storage_and_pickle_size_limits(tmp_path, monkeypatch):
    from reachjax.value import deepreach_io

    # a storage record claiming 300 MB (a zip bomb would inflate to it) is refused before reading
    path = _synthetic(tmp_path, monkeypatch, {"w": ("0", "FloatStorage", 75_000_000, 0, (10,), (1,), False)},
                      {"0": np.zeros(10, "<f4").tobytes()})
    with pytest.raises(CheckpointError, match=r"exceeds the limits \(268,435,456 bytes per storage"):
        load_state_dict(path)
    ok = _synthetic(tmp_path, monkeypatch, {"w": ("0", "FloatStorage", 4, 0, (4,), (1,), False)},
                    {"0": np.zeros(4, "<f4").tobytes()})
    monkeypatch.setattr(deepreach_io, "MAX_PICKLE_BYTES", 64)
    with pytest.raises(CheckpointError, match=r"data\.pkl of .* bytes exceeds the limit of 64 bytes"):
        load_state_dict(ok)


def test_loading_with_the_wrong_normalisation_is_refused_naming_the_field(tmp_path):
    import shutil
    import warnings

    from reachjax.systems import make_system
    from reachjax.training.loading import CheckpointSettingsError, load_value_model
    from reachjax.value.normalisation import default_normalisation

    poor = pretrained_path("dubins3d_poor_avoid")
    system = make_system("dubins3d")
    with pytest.raises(CheckpointSettingsError, match=r"angle_alpha_factor is 1.0 in .*settings.json.*normalisation "
                                                      r"has 1.2"):
        load_value_model(poor, system, normalisation=default_normalisation(system))  # the default factor is 1.2
    value = load_value_model(poor)                             # system and normalisation from the settings file
    assert value.system == make_system("dubins3d", "avoid")
    assert value.model.normalisation == default_normalisation(system, angle_alpha_factor=1.0)
    assert load_value_model(poor, system).model == value.model  # a given system agrees; the settings normalise
    with pytest.raises(CheckpointSettingsError, match="mode is 'avoid'"):
        load_value_model(poor, make_system("dubins3d", "reach"))
    # without a settings file: the given normalisation is assumed, and said
    alone = tmp_path / "poor.pth"
    shutil.copy(poor, alone)
    with pytest.warns(UserWarning, match="no settings file beside it; assuming the normalisation given"):
        load_value_model(alone, system, normalisation=default_normalisation(system, angle_alpha_factor=1.0))
    with pytest.warns(UserWarning, match=r"assuming the normalisation default of dubins3d \(state_var=\(1.0, 1.0, "
                                         r"3.769911\)"):
        load_value_model(alone, system)
    with pytest.raises(ValueError, match="pass system="):
        load_value_model(alone)
    # a <file>.json beside it counts too
    (tmp_path / "poor.pth.json").write_text('{"system": "dubins3d", "mode": "avoid", "angle_alpha_factor": 1.0}')
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_value_model(alone).model.normalisation.angle_alpha_factor == 1.0
