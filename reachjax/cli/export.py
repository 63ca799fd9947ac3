"""``export``: a certified safety filter as StableHLO modules and ``certificate.json``."""

from __future__ import annotations

from reachjax.cli.checkpoints import checkpoint_provenance, load_model
from reachjax.cli.options import add_system_arguments, positive_float, print_json
from reachjax.cli.systems import checkpoint_system, normalisation_from_args


def add_export_parser(sub) -> None:
    """The ``export`` sub-command."""
    p = sub.add_parser("export", help="export a certified safety filter (StableHLO + certificate.json)",
                       description="Build the safety filter of a verified network (docs/deploy.md) and write "
                                   "filter.stablehlo, monitor.stablehlo, claims.stablehlo and certificate.json "
                                   "to --out; reachjax/deploy/loader.py runs them without reachjax.")
    add_system_arguments(p)
    p.add_argument("--results", required=True, metavar="RESULTS.json",
                   help="the results.json of `verify` for this checkpoint (or its folder)")
    p.add_argument("--out", required=True, metavar="DIR", help="artifact folder (created)")
    p.add_argument("--filter-mode", default="switch", choices=("switch", "qp"),
                   help="switch: nominal input inside the set, safety policy near its edge; qp: the closest "
                        "input keeping dV/dt >= -alpha (V - level) (control-affine systems; default switch)")
    p.add_argument("--margin", type=float, default=0.0, help="V units: switch once V - level < margin (default 0)")
    p.add_argument("--alpha", type=positive_float("--alpha"), default=1.0, help="qp decay rate, 1/s (default 1)")
    p.add_argument("--platforms", default="cpu", help="comma-separated jax.export platforms (default cpu)")
    p.set_defaults(run=run_export)


def run_export(args) -> None:
    """Build and export the filter; prints a JSON summary."""
    from reachjax.certificates.files import load_verification
    from reachjax.deploy import SafetyFilter, export_filter

    system = checkpoint_system(args)
    results = load_verification(args.results)
    value = load_model(args.checkpoint, system, normalisation_from_args(args, system))
    safety_filter = SafetyFilter.from_verification(value, results, mode=args.filter_mode, margin=args.margin,
                                                   alpha=args.alpha)
    artifact = export_filter(safety_filter, args.out, platforms=tuple(args.platforms.split(",")),
                             extra={"results": str(args.results), **checkpoint_provenance(args.checkpoint)})
    print_json({"out": str(artifact.directory), "certificate": artifact.certificate["certificate"],
                "modules": artifact.certificate["modules"]})
