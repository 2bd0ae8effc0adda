"""Reaching the Panda's control unit: a quick TCP probe of FCI, then panda-py's connect, one-line errors.

libfranka's own connect blocks for about a minute on an address that does not answer, so
both ``tactilab doctor`` and :class:`~tactilab.robot.drivers.panda.PandaRobot` first try a
TCP connect to libfranka's command port with a short timeout.
"""

from __future__ import annotations

import socket

from tactilab.robot.drivers.errors import DeviceUnavailable, first_line, import_driver_module

__all__ = ["DEVICE", "CONNECT_FIX", "FCI_COMMAND_PORT", "fci_reachable", "import_panda_py", "open_panda"]

DEVICE = "Franka Panda"
CONNECT_FIX = "check the Ethernet cable, that FCI is activated in Desk and the brakes are open, and the robot IP"
FCI_COMMAND_PORT = 1337
"""libfranka's TCP command port; the control unit only accepts connections on it while FCI is active."""


def fci_reachable(robot_ip: str, timeout_s: float, port: int | None = None) -> tuple[bool, str]:
    """Whether the control unit accepts a TCP connection on libfranka's command port, and why not.

    Connects and closes again without sending anything; libfranka's server drops such a
    connection without effect on the robot.
    """
    port = FCI_COMMAND_PORT if port is None else port
    try:
        with socket.create_connection((robot_ip, port), timeout=timeout_s):
            return True, ""
    except TimeoutError:
        return False, f"no answer on TCP port {port} within {timeout_s:g} s"
    except ConnectionRefusedError:
        return False, f"TCP port {port} refused: FCI is not active"
    except OSError as exc:
        return False, exc.strerror or first_line(exc)


def import_panda_py():
    """``panda_py`` with its ``controllers`` submodule; DeviceUnavailable naming the pip extra if missing."""
    module = import_driver_module("panda_py", DEVICE, "panda-python", "panda")
    import_driver_module("panda_py.controllers", DEVICE, "panda-python", "panda")
    return module


def open_panda(module, robot_ip: str, realtime: bool, timeout_s: float):
    """``module.Panda(robot_ip)`` after the TCP probe; every failure is one :class:`DeviceUnavailable` line.

    ``realtime`` asks libfranka to enforce realtime scheduling (``RealtimeConfig.kEnforce``);
    otherwise panda-py's default ``kIgnore`` lets control run on a stock kernel.
    """
    ok, reason = fci_reachable(robot_ip, timeout_s)
    if not ok:
        raise DeviceUnavailable(DEVICE, f"cannot connect to {robot_ip} ({reason})", CONNECT_FIX)
    try:
        if realtime:
            return module.Panda(robot_ip, realtime_config=module.libfranka.RealtimeConfig.kEnforce)
        return module.Panda(robot_ip)
    except Exception as exc:  # noqa: BLE001 — NetworkException, IncompatibleVersion… arrive as RuntimeError
        incompatible = getattr(module, "IncompatibleVersionError", None)
        if incompatible is not None and isinstance(exc, incompatible):
            raise DeviceUnavailable(
                DEVICE,
                f"{robot_ip} speaks another libfranka protocol ({first_line(exc)})",
                "install the panda-python build for the robot's system version",
            ) from None
        raise DeviceUnavailable(DEVICE, f"cannot connect to {robot_ip} ({first_line(exc)})", CONNECT_FIX) from None
