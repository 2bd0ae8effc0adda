"""One error type for every hardware problem, worded for the operator, not the developer."""

from __future__ import annotations

import importlib
from types import ModuleType


class DeviceUnavailable(RuntimeError):
    """A device cannot be used: its package is missing, it is not found, or it refused to connect.

    ``str(error)`` is one line: ``"<device>: <problem> — <what to do>"``; the API and
    ``tactilab doctor`` show it as is, never a driver traceback.
    """

    def __init__(self, device: str, problem: str, fix: str):
        self.device = device
        self.problem = " ".join(str(problem).split())
        self.fix = " ".join(str(fix).split())
        super().__init__(f"{device}: {self.problem} — {self.fix}")


def first_line(exc: BaseException) -> str:
    """An exception as one line: its message's first line, whitespace collapsed (the type name if empty).

    Vendor libraries append diagnostics on further lines (libfranka's success rates, C++ traces).
    """
    return " ".join(((str(exc).strip().splitlines() or [""])[0] or type(exc).__name__).split())


def import_driver_module(module: str, device: str, package: str, extra: str) -> ModuleType:
    """Import a vendor module lazily; :class:`DeviceUnavailable` naming the pip extra when it is missing.

    Any import-time failure counts (a wheel whose shared library is missing, e.g.
    ``pyrealsense2`` without Debian's ``libusb-1.0-0``), and the reason is kept.
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and module.split(".")[0] != exc.name.split(".")[0]:
            reason = f"Python package {package!r} is installed but needs {exc.name!r}"
        else:
            reason = f"Python package {package!r} is not installed"
        raise DeviceUnavailable(device, reason, f"pip install 'tactilab[{extra}]'") from None
    except Exception as exc:  # noqa: BLE001 — a broken native wheel raises anything (OSError, ImportError…)
        raise DeviceUnavailable(
            device,
            f"{package!r} failed to import ({first_line(exc)})",
            f"reinstall with pip install 'tactilab[{extra}]' and check its system libraries",
        ) from None
