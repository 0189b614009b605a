"""The seam between Cia402Protocol and the protocols built on it stays small and explicit: a
registered subclass overrides the public DriveProtocol methods and the listed hooks only."""

from __future__ import annotations

import inspect

import pytest

from hw import protocols
from hw.cia402 import Cia402Protocol
from hw.protocol import DriveProtocol


def _overridden(cls: type) -> set[str]:
    """Methods `cls` or a class between it and Cia402Protocol defines over Cia402Protocol's."""
    out: set[str] = set()
    for klass in cls.__mro__:
        if klass is Cia402Protocol:
            break
        out |= {
            name
            for name, value in vars(klass).items()
            if callable(value) and name != "__init__" and hasattr(Cia402Protocol, name)
        }
    return out


def _registered_subclasses() -> list[type]:
    classes = [protocols.resolve(e.protocol) for e in protocols.PROTOCOLS.values()]
    return [c for c in classes if issubclass(c, Cia402Protocol) and c is not Cia402Protocol]


def test_the_elmo_protocol_is_checked() -> None:
    names = [c.__name__ for c in _registered_subclasses()]
    assert "ElmoProtocol" in names


@pytest.mark.parametrize("cls", _registered_subclasses(), ids=lambda c: c.__name__)
def test_a_subclass_overrides_only_the_public_api_and_the_hooks(cls: type) -> None:
    allowed = set(DriveProtocol.__abstractmethods__) | Cia402Protocol.SUBCLASS_HOOKS
    extra = sorted(_overridden(cls) - allowed)
    assert extra == [], f"{cls.__name__} overrides {extra}: not in Cia402Protocol.SUBCLASS_HOOKS"


def test_every_hook_exists() -> None:
    for name in Cia402Protocol.SUBCLASS_HOOKS:
        assert inspect.isfunction(getattr(Cia402Protocol, name)), name
