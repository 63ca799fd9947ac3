"""Plumbing shared by the packages: atomic files and locks, fingerprints, bounded reading of
untrusted files, work limits and provenance (no JAX here; ``reachjax.util.chunking``, which
needs JAX, is imported by its module path).
"""

from reachjax.util.files import DirectoryLocked as DirectoryLocked
from reachjax.util.files import atomic_save_npz as atomic_save_npz
from reachjax.util.files import atomic_write_bytes as atomic_write_bytes
from reachjax.util.files import atomic_write_json as atomic_write_json
from reachjax.util.files import check_output_dir as check_output_dir
from reachjax.util.files import check_output_file as check_output_file
from reachjax.util.files import directory_lock as directory_lock
from reachjax.util.files import to_json as to_json
from reachjax.util.fingerprint import UnfingerprintableError as UnfingerprintableError
from reachjax.util.fingerprint import code_fingerprint as code_fingerprint
from reachjax.util.fingerprint import fingerprint as fingerprint
from reachjax.util.fingerprint import package_versions as package_versions
from reachjax.util.limits import WorkLimitExceeded as WorkLimitExceeded
from reachjax.util.limits import check_rollout_work as check_rollout_work
from reachjax.util.limits import check_volume_samples as check_volume_samples
from reachjax.util.provenance import cpu_model as cpu_model
from reachjax.util.provenance import machine as machine
from reachjax.util.provenance import provenance_of as provenance_of
from reachjax.util.safe_load import load_npz as load_npz
from reachjax.util.safe_load import load_states as load_states
from reachjax.util.safe_load import read_json_object as read_json_object
from reachjax.util.safe_load import read_jsonl as read_jsonl
from reachjax.util.safe_load import validate_states as validate_states
