"""Shared helpers for the benchmark scripts: machine facts, Markdown tables, run-set variants."""

from __future__ import annotations

import datetime
import os
import platform
import subprocess


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{os.cpu_count()} cores (nproc), {cpu}, Python {platform.python_version()}, {datetime.date.today()}"


def table(headers: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def git_rev() -> str:
    """The commit of the lasersteer that runs (the imported package's tree, not the working
    directory's: an old version run from a worktree through PYTHONPATH names its own), with
    "+changes" when its sources differ from that commit."""
    import lasersteer

    src = os.path.dirname(os.path.abspath(lasersteer.__file__))
    try:
        rev = subprocess.run(["git", "-C", src, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             check=True).stdout.strip()
        changed = subprocess.run(["git", "-C", src, "status", "--porcelain", "--", "."], capture_output=True,
                                 text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + ("+changes" if changed else "")


def with_variant(config, variant: dict):
    """``config`` (a ``SimConfig``) with a variant's JSON overrides: its fields, and nested
    ``"control"``, ``"monitor"``, ``"gate"`` and ``"plant"`` objects for the ``ControlConfig``,
    ``MonitorConfig``, ``GateConfig`` and ``PlantConfig`` fields (``{"plant": {"frame_rate_hz": 60}}``:
    another camera; JSON lists become tuples)."""
    from dataclasses import replace

    variant = dict(variant)
    control = replace(config.control, **variant.pop("control", {}))
    monitor = replace(config.monitor, **variant.pop("monitor", {}))
    gate = replace(config.gate, **variant.pop("gate", {}))
    plant = replace(config.plant, **{k: tuple(v) if isinstance(v, list) else v
                                     for k, v in variant.pop("plant", {}).items()})
    return replace(config, control=control, monitor=monitor, gate=gate, plant=plant, **variant)
