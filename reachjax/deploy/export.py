"""One artifact per filter: StableHLO modules (``jax.export``) and ``certificate.json``.

``export_filter(f, out_dir)`` writes, with a symbolic batch size ``b``:

- ``filter.stablehlo``: ``(t f32[b], x f32[b, state_dim], u_nominal f32[b, control_dim]) ->
  (u f32[b, control_dim], active bool[b])``, ``SafetyFilter.filter`` per row;
- ``monitor.stablehlo``: ``(t f32[b], x f32[b, state_dim]) -> f32[b]``, the oriented margin;
- ``claims.stablehlo``: ``() -> u8[32]``, the SHA-256 of the certificate's claims, baked into
  the exported code, so that the loader ties the claims to the modules;
- ``certificate.json``: the claims (epsilon, beta, n, k, level, method, filter settings,
  disturbance model, system and policy fingerprints, state and control bounds, versions),
  the SHA-256 of each module, and ``artifact_sha256`` over all of it.

``reachjax/deploy/loader.py`` loads it with jax, numpy and the standard library alone.
The parameters are constants of the modules (float32); t is the time-to-go in seconds.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.deploy.filter import SafetyFilter, control_bounds
from reachjax.types import PathLike

#: Version of the artifact layout (``certificate.json``'s ``format``).
ARTIFACT_FORMAT = 1
MODULES = ("filter", "monitor", "claims")
#: The keys of ``certificate.json`` whose canonical JSON ``claims.stablehlo`` returns the SHA-256 of.
CLAIM_KEYS = ("format", "certificate", "filter", "system", "state", "control", "disturbance_model",
              "policy_fingerprint", "system_fingerprint", "time_to_go", "versions")

__all__ = ["ARTIFACT_FORMAT", "CLAIM_KEYS", "Artifact", "canonical_sha256", "export_filter"]


@dataclasses.dataclass(frozen=True)
class Artifact:
    """What ``export_filter`` wrote.

    Attributes:
        directory: the artifact folder.
        certificate: the content of ``certificate.json``.
        files: module name -> path of its ``.stablehlo`` file.
    """

    directory: Path
    certificate: dict
    files: dict


def canonical_sha256(data: Any) -> str:
    """SHA-256 hex of ``json.dumps(data, sort_keys=True, separators=(",", ":"))`` (the loader's rule)."""
    return hashlib.sha256(json.dumps(data, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _disturbance_model(f: SafetyFilter) -> str:
    s = f.system
    if not s.disturbance_dim:
        return f"none: {type(s).__name__} has no disturbance input (disturbance_dim 0)"
    return (f"worst case: d* = {type(s).__name__}.optimal_disturbance(x, grad_x V), the disturbance the "
            f"certificate's rollouts used, within disturbance_bounds {getattr(s, 'disturbance_bounds', None)!r}")


def claims_of(f: SafetyFilter) -> dict:
    """The claims part of ``certificate.json`` for filter ``f`` (JSON types only)."""
    from reachjax.systems import system_identity, system_to_dict
    from reachjax.util.files import to_json
    from reachjax.util.fingerprint import fingerprint, package_versions

    s, c = f.system, f.certificate
    lo, hi = control_bounds(s)
    claims = {
        "format": ARTIFACT_FORMAT,
        "certificate": {"method": c.method, "certified": c.certified, "valid": c.valid, "level": c.level, "k": c.k,
                        "n": c.n, "epsilon": c.epsilon, "beta": c.beta, "volume": c.volume.to_json(),
                        "set": s.mode.set_name(float(c.level))},  # type: ignore[arg-type]
        "filter": {"mode": f.mode, "margin": f.margin, "alpha": f.alpha,
                   "monitor": "sign * (V(t, x) - level), >= 0 inside the certified set",
                   "sign": s.mode.sign},
        "system": system_to_dict(s),
        "state": {"names": list(s.state_names), "test_box": [list(map(float, r)) for r in s.state_test_range],
                  "angle_dims": list(s.angle_dims), "units": "the system's own (see its docstring)"},
        "control": {"dim": s.control_dim, "low": lo.tolist(), "high": hi.tolist()},
        "disturbance_model": _disturbance_model(f),
        "policy_fingerprint": f.value.fingerprint(),
        "system_fingerprint": fingerprint(system_identity(s)),
        "time_to_go": {"t_max": float(s.t_max), "unit": "s",
                       "meaning": "t is the time left in the certified horizon, from t_max down to 0"},
        "versions": package_versions(),
    }
    return to_json(claims)


def _specs(f: SafetyFilter):
    b = jax.export.symbolic_shape("b")[0]
    s = f.system
    t = jax.ShapeDtypeStruct((b,), jnp.float32)
    x = jax.ShapeDtypeStruct((b, s.state_dim), jnp.float32)
    u = jax.ShapeDtypeStruct((b, s.control_dim), jnp.float32)
    return t, x, u


def _modules(f: SafetyFilter, claims_digest: bytes, platforms) -> dict[str, bytes]:
    t, x, u = _specs(f)
    digest = np.frombuffer(claims_digest, np.uint8).copy()

    def filt(t, x, u):
        out = jax.vmap(f.filter)(t, x, u)
        return out.u, out.active

    def monitor(t, x):
        return jax.vmap(f.monitor)(t, x)

    def claims():
        return jnp.asarray(digest, jnp.uint8)

    with jax.default_matmul_precision("highest"):  # as the library's rollouts evaluate V
        exported = {
            "filter": jax.export.export(jax.jit(filt), platforms=platforms)(t, x, u),
            "monitor": jax.export.export(jax.jit(monitor), platforms=platforms)(t, x),
            "claims": jax.export.export(jax.jit(claims), platforms=platforms)(),
        }
    return {name: bytes(e.serialize()) for name, e in exported.items()}


def export_filter(f: SafetyFilter, out_dir: PathLike, *, platforms: tuple[str, ...] = ("cpu",),
                  extra: dict | None = None) -> Artifact:
    """Write the artifact of ``f`` to ``out_dir`` (created; existing artifact files replaced).

    Args:
        f: the filter.
        out_dir: the folder.
        platforms: ``jax.export`` lowering platforms (``("cpu", "cuda")`` for both).
        extra: JSON entries recorded under ``"provenance"`` (checkpoint, results file...), not claims.
    """
    from reachjax.util.files import atomic_write_bytes, atomic_write_json, to_json

    if not isinstance(f, SafetyFilter):
        raise TypeError(f"f must be an rj.deploy.SafetyFilter; got {type(f).__name__}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    claims = claims_of(f)
    digest = bytes.fromhex(canonical_sha256(claims))
    blobs = _modules(f, digest, tuple(platforms))
    files = {}
    modules = {}
    for name, blob in blobs.items():
        files[name] = atomic_write_bytes(out / f"{name}.stablehlo", blob)
        modules[name] = {"file": f"{name}.stablehlo", "sha256": hashlib.sha256(blob).hexdigest()}
    signatures = {"filter": "(t f32[b], x f32[b, state_dim], u_nominal f32[b, control_dim]) -> "
                            "(u f32[b, control_dim], active bool[b])",
                  "monitor": "(t f32[b], x f32[b, state_dim]) -> f32[b]", "claims": "() -> u8[32]"}
    data = {**claims, "modules": modules, "signatures": signatures, "platforms": list(platforms),
            "provenance": to_json(extra or {})}
    data["artifact_sha256"] = canonical_sha256(data)
    atomic_write_json(out / "certificate.json", data)
    return Artifact(out, data, files)
