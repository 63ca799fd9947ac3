"""Command line: ``python -m reachjax {rollout,certify,verify,train,ground-truth,compare,pretrained,export} ...``.

The only package that parses arguments, prints results and chooses exit codes: every
command wires public library functions (which take and return Python values) and
saves what they return. A user error is one ``error:`` line and exit status 2.

Parsing, ``--help``, ``certify`` and argument errors import no JAX: each command imports
what it needs inside its functions, and the choices are plain copies (``reachjax.cli.options``;
a test pins them to the library's).

``--system`` takes a shipped name, a name an installed package registers (entry-point group
``reachjax.systems``) or an import path ``package.module:ClassName``; a class that is not
shipped is checked with ``reachjax.check_system`` before use. ``verify``, ``rollout`` and
``compare`` read the system a checkpoint records (a training run's ``config.json``, a DeepReach
``settings.json``) when ``--system`` is omitted; a flag that contradicts it is an error.

Modules: ``app`` (the parser and ``main``), ``options`` (shared choices, argument types and
options), ``systems`` (which system a command works on), ``checkpoints`` (loading and hashing
``--checkpoint``), ``config`` (``--config`` files), and one module per command or group:
``rollout``, ``certify``, ``verify``, ``train``, ``grid`` (``ground-truth``, ``compare``),
``export``, ``pretrained``.
"""

from reachjax.cli.app import build_parser as build_parser
from reachjax.cli.app import main as main
from reachjax.cli.checkpoints import checkpoint_provenance as checkpoint_provenance
from reachjax.cli.config import read_settings_file as read_settings_file
from reachjax.cli.config import settings_from_file as settings_from_file
from reachjax.cli.options import ACCURACIES as ACCURACIES
from reachjax.cli.options import BOUNDARIES as BOUNDARIES
from reachjax.cli.options import ENTRY_POINT_GROUP as ENTRY_POINT_GROUP
from reachjax.cli.options import FALSIFY_METHODS as FALSIFY_METHODS
from reachjax.cli.options import FINAL_CERTIFICATES as FINAL_CERTIFICATES
from reachjax.cli.options import MODES as MODES
from reachjax.cli.options import SYSTEM_NAMES as SYSTEM_NAMES
from reachjax.cli.options import TRAIN_PRESETS as TRAIN_PRESETS
from reachjax.cli.options import devices_arg as devices_arg
from reachjax.cli.options import parse_count as parse_count
from reachjax.cli.systems import check_system_arguments as check_system_arguments
from reachjax.cli.systems import system_from_args as system_from_args
from reachjax.cli.train import train_settings_from_args as train_settings_from_args
from reachjax.cli.verify import MAX_ROLLOUTS as MAX_ROLLOUTS
from reachjax.cli.verify import VerifyPlan as VerifyPlan
from reachjax.cli.verify import check_verify_arguments as check_verify_arguments
from reachjax.cli.verify import plan_verify as plan_verify
