"""``pretrained``: the DeepReach networks shipped with reachjax, one per line (no JAX)."""

from __future__ import annotations


def add_pretrained_parser(sub) -> None:
    """The ``pretrained`` sub-command."""
    p = sub.add_parser("pretrained", help="list the DeepReach networks shipped with reachjax",
                       description="Print each shipped network's name and file, one per line; pass "
                                   "--checkpoint pretrained:NAME (or the file) to the other commands.")
    p.set_defaults(run=run_pretrained)


def run_pretrained(args) -> None:
    """Print ``NAME<TAB>FILE`` for each shipped network."""
    from reachjax.zoo import pretrained_names, pretrained_path

    for name in pretrained_names():
        print(f"{name}\t{pretrained_path(name)}")
