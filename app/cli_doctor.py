"""``tactilab doctor``: which work-cell backends and devices are usable on this machine, and why not.

Each line names a backend or device, says ``usable`` or ``unavailable``, and gives the one-line
reason the driver itself would raise at connect (package to install, device not found, robot
not answering). Nothing here moves the robot or keeps a device open.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def sim_status() -> tuple[bool, str]:
    """The simulator is usable when pinocchio loads the Panda model."""
    try:
        from tactilab.robot.sim.arm import load_panda

        model, _, _ = load_panda()
    except Exception as exc:  # noqa: BLE001 — any failure is a reason to show, not a traceback
        from tactilab.robot.drivers.errors import first_line

        return False, f"cannot load the Panda model ({first_line(exc)})"
    return True, f"pinocchio Panda model loaded ({model.nq} joints)"


def doctor_report(hardware_config: str | Path | None = None, panda_timeout_s: float = 0.5) -> dict:
    """``{"backends": {...}, "devices": {...}}``, each entry ``{"usable": bool, "detail": str}``."""
    from tactilab.robot.drivers.evetac import evetac_status
    from tactilab.robot.drivers.gelsight_mini import gelsight_status
    from tactilab.robot.drivers.panda import panda_status
    from tactilab.robot.drivers.real_cell import load_real_cell_config
    from tactilab.robot.drivers.realsense import realsense_status
    from tactilab.robot.registry import WORKCELLS, workcell_entry

    config = load_real_cell_config(hardware_config)
    devices: dict[str, dict] = {}
    checks = {
        "panda": lambda: panda_status(config.panda, panda_timeout_s),
        "gelsight": lambda: gelsight_status(config.gelsight),
        "evetac": lambda: evetac_status(config.evetac),
        "realsense": lambda: realsense_status(config.realsense),
    }
    for name, check in checks.items():
        if name != "panda" and getattr(config, name) is None:
            devices[name] = {"usable": True, "detail": "not fitted (enabled = false in the hardware description)"}
            continue
        usable, detail = check()
        devices[name] = {"usable": bool(usable), "detail": detail}
    sim_ok, sim_detail = sim_status()
    backends = {"sim": {"usable": sim_ok, "detail": sim_detail, "description": workcell_entry("sim").description}}
    missing = [n for n, d in devices.items() if not d["usable"]]
    backends["real"] = {
        "usable": not missing,
        "detail": "every device answers" if not missing else f"unavailable: {', '.join(missing)} (see devices)",
        "description": workcell_entry("real").description,
    }
    for name in WORKCELLS:
        backends.setdefault(name, {"usable": None, "detail": "no check", "description": workcell_entry(name).description})
    return {
        "backends": backends,
        "devices": devices,
        "hardware_config": None if hardware_config is None else str(hardware_config),
    }


def cmd_doctor(args: argparse.Namespace) -> int:
    try:
        report = doctor_report(args.hardware_config, args.panda_timeout)
    except ValueError as exc:  # a bad hardware description
        print(f"error: {exc}")
        return 2
    if not args.json:
        print("backends:")
        for name, entry in report["backends"].items():
            print(f"  {name:<10} {'usable' if entry['usable'] else 'unavailable':<12} {entry['detail']}")
        print("devices (backend real):")
        for name, entry in report["devices"].items():
            print(f"  {name:<10} {'usable' if entry['usable'] else 'unavailable':<12} {entry['detail']}")
    print(json.dumps(report))
    return 0 if report["backends"]["sim"]["usable"] else 1


def add_doctor_command(sub) -> None:
    doctor = sub.add_parser("doctor", help="list every work-cell backend and device and whether it is usable here")
    doctor.add_argument("--hardware-config", default=None, metavar="TOML", help="hardware description of the real cell")
    doctor.add_argument("--panda-timeout", type=float, default=0.5, help="seconds to wait for the robot to answer")
    doctor.add_argument("--json", action="store_true", help="only the JSON line")
    doctor.set_defaults(func=cmd_doctor)
