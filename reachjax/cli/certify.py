"""``certify``: epsilon from N rollouts with k violations (no JAX)."""

from __future__ import annotations

import json

from reachjax.cli.options import parse_count


def add_certify_parser(sub) -> None:
    """The ``certify`` sub-command."""
    p = sub.add_parser("certify", help="epsilon from N rollouts with k violations",
                       description="Robust-scenario / conformal certificate (docs/method.md §5): prints JSON.")
    p.add_argument("--n", required=True, help="number of i.i.d. rollouts N (integer >= 1)")
    p.add_argument("--k", required=True, help="number of violations k (integer, 0 <= k <= N)")
    p.add_argument("--beta", required=True, help="confidence parameter beta in (0, 1)")
    p.set_defaults(run=run_certify)


def run_certify(args) -> None:
    """Print ``certificate_summary(N, k, beta)`` as JSON."""
    from reachjax.certificates.scenario import certificate_summary

    beta = float(args.beta)
    n = parse_count(args.n, "--n")
    if n < 1:
        raise ValueError(f"--n must be at least 1 (a certificate needs rollouts); got {n}")
    summary = certificate_summary(n, parse_count(args.k, "--k"), beta)
    print(json.dumps(summary, indent=2))
