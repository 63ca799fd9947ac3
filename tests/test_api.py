"""The public API: ``import reachjax as rj`` gives every name of ``rj.__all__``, documented."""

import inspect

import reachjax as rj


def test_every_public_name_imports_and_is_documented():
    assert isinstance(rj.__version__, str) and rj.__version__
    assert len(rj.__all__) == len(set(rj.__all__)) >= 20
    for name in rj.__all__:
        obj = getattr(rj, name)
        if callable(obj):
            assert inspect.getdoc(obj), f"rj.{name} has no docstring"


def test_verification_defaults_state_their_cost():
    doc = inspect.getdoc(rj.VerifySettings)
    assert "75,683" in doc and '"auto"' in doc
    assert rj.VerifySettings(n=10, epsilon=0.1, beta=0.1).selection == "auto"
