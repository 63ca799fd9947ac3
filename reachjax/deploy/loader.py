"""Load and run an exported safety filter with jax, numpy and the standard library alone.

This file imports nothing from reachjax: copy it beside the artifact, or import it by path::

    spec = importlib.util.spec_from_file_location("filter_loader", "loader.py")
    loader = importlib.util.module_from_spec(spec); spec.loader.exec_module(loader)
    f = loader.load_filter("artifact/")
    u, active = f.filter(t, x, u_nominal)   # t (b,), x (b, state_dim), u_nominal (b, control_dim)
    margin = f.monitor(t, x)                # (b,), >= 0 inside the certified set

``load_filter`` refuses (``ArtifactError``, naming the file and what differs) an artifact whose
``certificate.json`` was edited (its ``artifact_sha256``), whose module files do not match the
SHA-256 it records, or whose claims differ from the digest baked into ``claims.stablehlo``.
The SHA-256 checks catch edits and corruption, not a forger who rewrites every file: for that,
sign the folder.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import jax
import numpy as np

FORMAT = 1
MODULES = ("filter", "monitor", "claims")
#: Keys of certificate.json covered by the digest in claims.stablehlo (reachjax.deploy.export.CLAIM_KEYS).
CLAIM_KEYS = ("format", "certificate", "filter", "system", "state", "control", "disturbance_model",
              "policy_fingerprint", "system_fingerprint", "time_to_go", "versions")


class ArtifactError(ValueError):
    """An artifact that is incomplete, edited or corrupt."""


def canonical_sha256(data: Any) -> str:
    """SHA-256 hex of the canonical JSON (sorted keys, no spaces)."""
    return hashlib.sha256(json.dumps(data, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


class LoadedFilter:
    """An exported filter: ``filter(t, x, u_nominal) -> (u, active)``, ``monitor(t, x)``; numpy in and out.

    Attributes:
        certificate: the content of ``certificate.json`` (checked).
        directory: where it was loaded from.
    """

    def __init__(self, directory: Path, certificate: dict, modules: dict):
        self.directory = directory
        self.certificate = certificate
        self._modules = modules
        self.state_dim = len(certificate["state"]["names"])
        self.control_dim = int(certificate["control"]["dim"])

    @property
    def level(self) -> float:
        return float(self.certificate["certificate"]["level"])

    @property
    def epsilon(self) -> float:
        return float(self.certificate["certificate"]["epsilon"])

    def _inputs(self, t, x, u=None):
        x = np.asarray(x, np.float32)
        if x.ndim != 2 or x.shape[1] != self.state_dim:
            raise ValueError(f"x must have shape (b, {self.state_dim}); got {x.shape}")
        t = np.broadcast_to(np.asarray(t, np.float32), (x.shape[0],)).copy()
        if u is None:
            return t, x
        u = np.asarray(u, np.float32)
        if u.shape != (x.shape[0], self.control_dim):
            raise ValueError(f"u_nominal must have shape ({x.shape[0]}, {self.control_dim}); got {u.shape}")
        return t, x, u

    def filter(self, t, x, u_nominal) -> tuple[np.ndarray, np.ndarray]:
        """``(u (b, control_dim), active (b,))`` at time-to-go ``t`` (scalar or ``(b,)``, seconds)."""
        u, active = self._modules["filter"].call(*self._inputs(t, x, u_nominal))
        return np.asarray(u), np.asarray(active)

    def monitor(self, t, x) -> np.ndarray:
        """``(b,)`` oriented margin to the certified level (``>= 0`` inside the set)."""
        return np.asarray(self._modules["monitor"].call(*self._inputs(t, x)))


def _read(path: Path, what: str) -> bytes:
    if not path.is_file():
        raise ArtifactError(f"{path}: {what} is missing")
    return path.read_bytes()


def _check_certificate(path: Path) -> dict:
    try:
        data = json.loads(_read(path, "certificate.json"))
    except json.JSONDecodeError as err:
        raise ArtifactError(f"{path} is not valid JSON ({err})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ArtifactError(f"{path}: expected an artifact of format {FORMAT}; got format {found!r}")
    recorded = data.pop("artifact_sha256", None)
    actual = canonical_sha256(data)
    if recorded != actual:
        raise ArtifactError(f"{path} was modified after export: artifact_sha256 {recorded!r} does not match its "
                            f"content ({actual}); re-export the filter instead of editing certificate.json")
    data["artifact_sha256"] = recorded
    return data


def load_filter(directory) -> LoadedFilter:
    """Check and load the artifact in ``directory`` (``ArtifactError`` if it fails a check)."""
    directory = Path(directory)
    cert = _check_certificate(directory / "certificate.json")
    modules = {}
    for name in MODULES:
        entry = (cert.get("modules") or {}).get(name) or {}
        path = directory / str(entry.get("file", f"{name}.stablehlo"))
        blob = _read(path, f"the {name} module")
        digest = hashlib.sha256(blob).hexdigest()
        if digest != entry.get("sha256"):
            raise ArtifactError(f"{path}: SHA-256 {digest} differs from the {entry.get('sha256')!r} recorded in "
                                "certificate.json: the module was replaced or corrupted")
        modules[name] = jax.export.deserialize(bytearray(blob))
    baked = bytes(np.asarray(modules["claims"].call(), np.uint8)).hex()
    claims = canonical_sha256({key: cert.get(key) for key in CLAIM_KEYS})
    if baked != claims:
        raise ArtifactError(f"{directory / 'certificate.json'}: its claims (level, epsilon, fingerprints...) hash "
                            f"to {claims}, but the exported modules were built for claims hashing to {baked}: "
                            "certificate.json does not describe these modules")
    return LoadedFilter(directory, cert, modules)
