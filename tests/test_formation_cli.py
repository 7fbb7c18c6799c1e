"""``swarmd formation preview``: phases, slots and peaks from a real config file."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

import pytest

from swarmd.cli.main import main
from swarmd.cli.operator import format_acks
from swarmd.comms.messages import Ack, CommandKind, Reason
from swarmd.config import load_config


def write(tmp_path: Path, data: dict[str, Any]) -> Path:
    def value(v: Any) -> str:
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines: list[str] = []
    for section, body in data.items():
        if isinstance(body, list):
            for item in body:
                lines.append(f"[[{section}]]")
                lines += [f"{k} = {value(v)}" for k, v in item.items()]
        else:
            lines.append(f"[{section}]")
            lines += [f"{k} = {value(v)}" for k, v in body.items()]
    path = tmp_path / "swarm.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_preview_json_for_the_paper_config(
    circle4_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["formation", "preview", str(circle4_path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    phases = [p["phase"] for p in data["phases"]]
    assert phases == ["assemble", "settle", "ramp_up", "hold", "ramp_down", "stopped"]
    hold = data["phases"][3]
    assert hold["duration_s"] == pytest.approx(30.0)
    assert data["phases"][-1]["t_end_s"] is None
    assert data["formation"]["phase_deg"] == pytest.approx(45.0, abs=0.5)
    assert sorted(d["slot"] for d in data["drones"]) == [0, 1, 2, 3]
    for d in data["drones"]:
        assert d["peak_speed_mps"] == pytest.approx(1.0, abs=1e-3)
        assert d["peak_accel_mps2"] <= 4.0
        assert d["slot_ned"][2] == pytest.approx(-1.5)


def test_preview_text_at_two_mps_reports_the_papers_peak(
    circle4_data: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    circle4_data["formation"]["speed_mps"] = 2.0
    path = write(tmp_path, circle4_data)
    assert tomllib.loads(path.read_text()) == circle4_data
    assert main(["formation", "preview", str(path)]) == 0
    out = capsys.readouterr().out
    assert "formation circle" in out and "2.0 m/s" in out
    for phase in ("assemble", "ramp_up", "hold", "ramp_down", "stopped"):
        assert phase in out
    rows = [
        ln.split() for ln in out.splitlines() if ln.strip().startswith(("0 d", "1 d", "2 d", "3 d"))
    ]
    assert len(rows) == 4
    assert [float(r[-1]) for r in rows] == pytest.approx([4.0] * 4, abs=0.01)
    assert [float(r[-2]) for r in rows] == pytest.approx([2.0] * 4, abs=0.01)


def test_preview_refuses_bad_input(
    circle4_data: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    del circle4_data["drones"][1]["start_ned"]
    path = write(tmp_path, circle4_data)
    assert main(["formation", "preview", str(path)]) == 2
    assert "d1" in capsys.readouterr().err
    assert main(["formation", "preview", str(tmp_path / "missing.toml")]) == 2
    assert main(["formation", "preview", str(path), "--dt", "0"]) == 2


@pytest.mark.parametrize("speed", ["0", "-1.5", "nan", "fast"])
def test_formation_start_refuses_a_speed_that_is_not_positive(
    speed: str, circle4_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before, 0 or a negative speed silently flew the config's speed."""
    with pytest.raises(SystemExit) as exit_info:
        main(["formation", "start", "--config", str(circle4_path), "--speed", speed])
    assert exit_info.value.code == 2
    assert "argument --speed" in capsys.readouterr().err


def test_an_unknown_log_level_is_a_usage_error_not_a_traceback(
    circle4_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--config", str(circle4_path), "--drone", "0", "--log-level", "verbose"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'verbose'" in err and "Traceback" not in err


def test_formation_start_above_the_safety_speed_is_refused_before_sending(
    circle4_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["formation", "start", "--config", str(circle4_path), "--speed", "4.9"])
    assert code == 2
    assert "--speed 4.9: above safety.max_speed_mps 2.5 m/s" in capsys.readouterr().err


def test_refusals_say_why_in_words(circle4_path: Path) -> None:
    cfg = load_config(circle4_path)
    acks = {
        0: Ack(0.0, 7, CommandKind.FORMATION_START, False, Reason.BAD_PHASE, "ready"),
        1: Ack(0.0, 7, CommandKind.FORMATION_START, False, Reason.ESTIMATE_NOT_READY, "hold"),
        2: Ack(0.0, 7, CommandKind.FORMATION_START, True, Reason.OK, "formation"),
    }
    text = format_acks(cfg, CommandKind.FORMATION_START, acks, [0, 1, 2, 3])
    names = [cfg.drone(i).name for i in range(4)]
    assert f"  {names[0]}: formation_start is not allowed in ready (only in hold)" in text
    assert f"  {names[1]}: no fresh relative-position estimate yet" in text
    assert f"  {names[2]}:" not in text.split("refused because:")[1]
    assert "NO ANSWER" in text


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["status", "--timeout", "inf"], "argument --timeout: must be a finite number"),
        (["land", "--timeout", "-1"], "argument --timeout: must be a finite number"),
        (["bench", "gap", "--sizes", "abc"], "argument --sizes: not comma-separated integers"),
        (["bench", "gap", "--sizes", "4,1"], "argument --sizes: a swarm has at least 2 drones"),
    ],
)
def test_arguments_that_cannot_work_are_usage_errors(
    argv: list[str], message: str, circle4_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if argv[0] != "bench":
        argv = [*argv, "--config", str(circle4_path)]
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
