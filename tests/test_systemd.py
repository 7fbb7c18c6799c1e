"""The shipped unit passes ``systemd-analyze verify`` cleanly and declares what the daemon relies on."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from swarmd.flight.config import FlightConfig

from .conftest import REPO

UNIT = REPO / "systemd" / "swarmd@.service"


def _unit_text() -> str:
    return UNIT.read_text()


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_unit_verifies_without_warnings(tmp_path: Path) -> None:
    swarmd = Path(sys.executable).with_name("swarmd")
    assert swarmd.exists()
    unit = tmp_path / "swarmd@3.service"  # an instance name, as systemctl would start it
    unit.write_text(_unit_text().replace("/opt/swarmd/venv/bin/swarmd", str(swarmd)))
    out = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert out.stderr.strip() == "", out.stderr


def test_unit_has_the_safety_relevant_settings() -> None:
    settings = {}
    for line in _unit_text().splitlines():
        if "=" in line and not line.startswith("#"):
            key, value = line.split("=", 1)
            settings.setdefault(key, []).append(value)
    assert settings["Type"] == ["notify"]
    assert settings["Restart"] == ["on-failure"]
    assert settings["WatchdogSec"] == ["5s"]
    assert settings["NoNewPrivileges"] == ["yes"]
    assert settings["ProtectSystem"] == ["strict"]
    assert settings["LoadCredential"] == ["swarm.key:/etc/swarmd/swarm.key"]
    assert "--drone %i" in settings["ExecStart"][0]
    assert "dialout" in settings["SupplementaryGroups"][0]
    # the compiled GAP kernels need a writable cache outside the read-only venv
    assert settings["CacheDirectory"] == ["swarmd"]
    assert "NUMBA_CACHE_DIR=/var/cache/swarmd/numba" in settings["Environment"]
    assert "/var/cache/swarmd" in settings["ReadWritePaths"][0].split()
    assert settings["MemoryDenyWriteExecute"] == ["no"]  # numba writes machine code
    # a stop while airborne lands first: systemd must not kill the daemon during that wait
    stop_s = float(settings["TimeoutStopSec"][0].removesuffix("s"))
    assert stop_s >= FlightConfig().stop_land_timeout_s + 10.0


def test_kernels_are_cached_where_numba_cache_dir_points(tmp_path: Path) -> None:
    """What ``swarmd run`` compiles before READY lands in the service's cache directory."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    code = "from swarmd.daemon.build import prepare_kernels; prepare_kernels(17)"
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=300)
    for module in ("residuals", "tour_search"):
        assert list(tmp_path.rglob(f"{module}.*.nbi")), f"no numba cache index for {module}"
