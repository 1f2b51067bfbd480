"""The optional parts of hapbridge and the extra that installs each.

A site PC needs neither Pinocchio nor matplotlib: ``pip install hapbridge``
runs ``run``, ``check``, ``demo``, ``devices``, ``audit`` and the chapter-3
``sim`` scenarios (``--no-figures``). The chapter-5/6 mobile scenarios need the
``[mobile]`` extra (Pinocchio, eigenpy), PNG figures the ``[figures]`` extra
(matplotlib). A command that needs one says which, before it starts the work
(:func:`require`), instead of failing with an ``ImportError`` half way.
"""

from __future__ import annotations

import importlib

from hapbridge.errors import MissingExtraError

EXTRAS: dict[str, tuple[str, ...]] = {
    "mobile": ("pinocchio", "eigenpy"),   # pip package "pin" provides the module "pinocchio"
    "figures": ("matplotlib",),
}
"""Extra name -> the modules it provides (as pyproject.toml's optional dependencies)."""


def require(extra: str, what: str) -> None:
    """Import the modules of ``extra``; raise :class:`MissingExtraError` naming it when one is missing.

    Parameters
    ----------
    extra : str
        A key of :data:`EXTRAS`.
    what : str
        What needs it, for the message (``"the chapter-5/6 mobile scenarios"``).
    """
    for module in EXTRAS[extra]:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise MissingExtraError(what, extra, module) from exc


__all__ = ["EXTRAS", "require"]
