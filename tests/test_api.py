"""The public API: ``import reachjax as rj`` gives every name of ``rj.__all__``, documented and type-hinted."""

import importlib
import inspect
import typing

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
    assert "36,823" in doc and '"auto"' in doc
    assert rj.VerifySettings(n=10, epsilon=0.1, beta=0.1).selection == "auto"


# ---- explicit type hints ------------------------------------------------------------------------------

#: Public names whose modules (verification, rollout, early_exit) are being edited elsewhere:
#: hinted later. A name hinted since must leave this set (checked below).
HINTS_PENDING: set[str] = set()
#: Modules of those names: their other public functions are exempt for the same reason.
HINTS_PENDING_MODULES: set[str] = set()


def _unhinted(fn) -> list[str]:
    """Parameters of ``fn`` without an annotation (``self``/``cls``, ``*args``, ``**kwargs`` exempt),
    plus ``"return"`` when the return is unannotated; the hints must resolve."""
    sig = inspect.signature(fn)
    missing = [p.name for p in sig.parameters.values()
               if p.name not in ("self", "cls") and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
               and p.annotation is inspect.Parameter.empty]
    if sig.return_annotation is inspect.Signature.empty:
        missing.append("return")
    typing.get_type_hints(fn)  # a NameError here is a typo in a hint
    return missing


def _callables(name: str, obj) -> list[tuple[str, object]]:
    """``(qualified name, function)`` of a public function, or of a class's public methods
    (``__init__`` and ``__call__`` included, properties by their getter) defined in its own body."""
    if not inspect.isclass(obj):
        return [(name, obj)] if inspect.isfunction(obj) else []
    out = []
    for attr, member in vars(obj).items():
        if attr.startswith("_") and attr not in ("__init__", "__call__"):
            continue
        fn = member.__func__ if isinstance(member, (staticmethod, classmethod)) else member
        fn = fn.fget if isinstance(fn, property) else fn
        if inspect.isfunction(fn) and fn.__module__ != "typing":  # a Protocol's generated __init__
            out.append((f"{name}.{attr}", fn))
    return out


def _missing_hints(objects: dict) -> dict[str, list[str]]:
    return {qual: gaps for name, obj in objects.items() for qual, fn in _callables(name, obj)
            if (gaps := _unhinted(fn))}


def test_every_public_callable_has_type_hints():
    public = {name: getattr(rj, name) for name in rj.__all__ if name not in HINTS_PENDING}
    missing = _missing_hints(public)
    assert not missing, f"public callables without type hints (parameters / return): {missing}"
    still_pending = _missing_hints({name: getattr(rj, name) for name in HINTS_PENDING})
    hinted = sorted(n for n in HINTS_PENDING if not any(q.split(".")[0] == n for q in still_pending))
    assert not hinted, f"{hinted} are fully hinted now: remove them from HINTS_PENDING"


def test_public_functions_of_the_public_modules_have_type_hints():
    modules = {getattr(getattr(rj, name), "__module__", None) for name in rj.__all__} - {None}
    modules -= HINTS_PENDING_MODULES
    assert {"reachjax.grid.metrics", "reachjax.value.base", "reachjax.certificates.scenario"} <= modules
    found = {}
    for module_name in sorted(modules):
        module = importlib.import_module(module_name)
        found.update({f"{module_name}.{name}": obj for name, obj in vars(module).items()
                      if not name.startswith("_") and getattr(obj, "__module__", None) == module_name})
    missing = _missing_hints(found)
    assert not missing, f"public functions without type hints (parameters / return): {missing}"


def test_the_hint_check_can_fail():
    def bare(x, *args, y: int = 0, **kwargs) -> None:
        """No hint on x."""

    def unreturned(self, x: int):
        """No return hint."""

    class Thing:
        def method(self, x: int) -> int:
            return x

        @property
        def size(self):
            return 0

    assert _unhinted(bare) == ["x"] and _unhinted(unreturned) == ["return"]
    assert _missing_hints({"Thing": Thing}) == {"Thing.size": ["return"]}
