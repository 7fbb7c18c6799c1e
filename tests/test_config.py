"""Config validation: every shipped config loads; each broken one names its problem and path."""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from swarmd.config import ConfigError, load_config, parse_config
from swarmd.config.schema import SecretError, SwarmSection

from .conftest import REPO


@pytest.mark.parametrize("path", sorted((REPO / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_shipped_configs_are_valid(path: Path) -> None:
    cfg = load_config(path)
    assert cfg.n_drones >= 2


def test_circle4_matches_the_paper(circle4_path: Path) -> None:
    cfg = load_config(circle4_path)
    assert cfg.n_drones == 4
    assert cfg.formation.shape == "circle"
    assert cfg.formation.size_m == 1.0
    assert cfg.formation.accel_max_mps2 == 4.0
    assert [d.marker_id for d in cfg.drones] == [1, 2, 3, 4]


def _issues(data: dict[str, Any]) -> list[str]:
    with pytest.raises(ConfigError) as info:
        parse_config(data)
    return [str(i) for i in info.value.issues]


def test_unknown_key_is_reported_with_its_path(circle4_data: dict[str, Any]) -> None:
    data = copy.deepcopy(circle4_data)
    data["drones"][2]["colour"] = "red"
    assert _issues(data) == ["drones[2].colour: unknown key"]


def test_duplicate_marker_id(circle4_data: dict[str, Any]) -> None:
    data = copy.deepcopy(circle4_data)
    data["drones"][3]["marker_id"] = 2
    assert _issues(data) == ["drones: duplicate marker_id 2"]


def test_negative_gain(circle4_data: dict[str, Any]) -> None:
    data = copy.deepcopy(circle4_data)
    data["control"] = {"kp": -1.0}
    (issue,) = _issues(data)
    assert issue.startswith("control.kp: Input should be greater than 0")


def test_formation_outside_geofence(circle4_data: dict[str, Any]) -> None:
    data = copy.deepcopy(circle4_data)
    data["formation"]["size_m"] = 3.9
    assert _issues(data) == [
        "formation: spans N -3.90..3.90 m, E -3.90..3.90 m, outside the geofence "
        "N -4.00..4.00 m, E -4.00..4.00 m (with 0.25 m margin)"
    ]


def test_several_errors_are_all_reported(circle4_data: dict[str, Any]) -> None:
    data = copy.deepcopy(circle4_data)
    data["drones"][1]["uwb_node_id"] = 0
    data["drones"][0]["name"] = "d1"
    data["formation"]["speed_mps"] = 2.1  # 4.41 m/s^2 centripetal on a 1 m circle
    issues = _issues(data)
    assert "drones: duplicate name d1" in issues
    assert "drones: duplicate uwb_node_id 0" in issues
    assert any("centripetal" in i for i in issues)


def test_indices_must_be_in_order(circle4_data: dict[str, Any]) -> None:
    data = copy.deepcopy(circle4_data)
    data["drones"][0]["index"], data["drones"][1]["index"] = 1, 0
    assert any("indices must be 0..3 in order" in i for i in _issues(data))


def test_secret_from_env_and_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TEST_SWARM_KEY", "0123456789abcdef0123")
    assert (
        SwarmSection(name="s", secret_env="TEST_SWARM_KEY").read_secret() == b"0123456789abcdef0123"
    )
    key = tmp_path / "swarm.key"
    key.write_bytes(b"k" * 32 + b"\n")
    assert SwarmSection(name="s", secret_file=key).read_secret() == b"k" * 32
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(tmp_path))
    assert SwarmSection(name="s", secret_file=Path("swarm.key")).read_secret() == b"k" * 32
    monkeypatch.setenv("TEST_SWARM_KEY", "short")
    with pytest.raises(SecretError, match="at least 16"):
        SwarmSection(name="s", secret_env="TEST_SWARM_KEY").read_secret()
    with pytest.raises(SecretError, match="cannot read"):
        SwarmSection(name="s", secret_file=tmp_path / "missing").read_secret()


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "swarmd", *args], capture_output=True, text=True, timeout=60
    )


def test_cli_check_ok(circle4_path: Path) -> None:
    out = _cli("config", "check", str(circle4_path))
    assert out.returncode == 0, out.stderr
    assert "4 drones" in out.stdout


def test_cli_check_broken_file_exits_2_without_traceback(
    tmp_path: Path, circle4_path: Path
) -> None:
    text = circle4_path.read_text()
    text = text.replace("marker_id = 4", "marker_id = 1").replace(
        "size_m = 1.0", "size_m = 1.0\nsizee = 2"
    )
    text = text.replace("[safety]", "[control]\nkv = -2.0\n\n[safety]")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    out = _cli("config", "check", str(bad))
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    lines = [ln.strip() for ln in out.stderr.splitlines()[1:]]
    assert "formation.sizee: unknown key" in lines
    assert any(ln.startswith("control.kv: Input should be greater than 0") for ln in lines)
    assert "drones: duplicate marker_id 1" in lines
    assert len(lines) == 3


def test_cli_check_syntax_error(tmp_path: Path) -> None:
    bad = tmp_path / "syntax.toml"
    bad.write_text("[swarm\nname = 1\n")
    out = _cli("config", "check", str(bad))
    assert out.returncode == 2
    assert "TOML syntax error" in out.stderr


def test_cli_show_resolves_defaults(circle4_path: Path) -> None:
    out = _cli("config", "show", str(circle4_path), "--json")
    assert out.returncode == 0
    assert '"huber_k"' in out.stdout  # an estimator default not present in the file
    text = _cli("config", "show", str(circle4_path))
    assert "[estimator]" in text.stdout
