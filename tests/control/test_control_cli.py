"""`cwbc control` end to end: the keyboard through a pseudo-terminal (keys in, screen out), a
command script, JSON lines on stdin, a robot on the emulator, and `cwbc replay` of the logs."""

from __future__ import annotations

import json
import os
import pty
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CWBC = [sys.executable, "-m", "cwbc_cli.main"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "COLUMNS": "120"}


def _events(log: Path, name: str) -> list[dict]:
    return [r for r in map(json.loads, log.read_text().splitlines()) if r.get("event") == name]


class _Pty:
    """`cwbc control` on the slave side of a pty; we hold the master (keys in, screen out)."""

    def __init__(self, *args: str):
        pid, fd = pty.fork()
        if pid == 0:  # child
            os.chdir(ROOT)
            os.execvpe(sys.executable, [sys.executable, "-m", "cwbc_cli.main", "control", *args], ENV)
        self.pid, self.fd, self.screen = pid, fd, ""
        self.status = None

    def read_until(self, pattern: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if re.search(pattern, self.screen):
                return True
            r, _, _ = select.select([self.fd], [], [], 0.1)
            if r:
                try:
                    data = os.read(self.fd, 65536)
                except OSError:  # the child closed the terminal
                    break
                if not data:
                    break
                self.screen += data.decode("utf-8", errors="replace")
        return bool(re.search(pattern, self.screen))

    def send(self, keys: str) -> None:
        os.write(self.fd, keys.encode())

    def wait(self, timeout: float) -> int | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.read_until("$^", 0.05)  # keep draining the screen
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.status = os.waitstatus_to_exitcode(status)
                return self.status
        return None

    def close(self) -> None:
        if self.status is None:
            try:
                os.kill(self.pid, signal.SIGKILL)
                os.waitpid(self.pid, 0)
            except (ProcessLookupError, ChildProcessError):
                pass
        os.close(self.fd)


def test_keyboard_session_through_a_pty(tmp_path):
    log = tmp_path / "kb.jsonl"
    term = _Pty("--operator", "keyboard", "--duration", "20", "--log", str(log))
    try:
        assert term.read_until(r"mode: balanced", 30), f"no live display; screen:\n{term.screen[-2000:]}"
        assert "tip error" in term.screen and "keys: 1-9 segment" in term.screen
        term.send("2www")  # segment 2, bend c1 three presses
        assert term.read_until(r"last: key w: jog 2 c1 \+1 \(accepted\)", 10), term.screen[-1500:]
        term.send("c")
        assert term.read_until(r"mode: clearance", 10), term.screen[-1500:]
        term.send("S")  # segment 2 stiff
        assert term.read_until(r"mode: clearance\+segment-stiff\(2\)", 10), term.screen[-1500:]
        term.send("q")
        code = term.wait(20)
        assert code == 0, f"exit {code}; screen:\n{term.screen[-2000:]}"
        assert "stop: QUIT" in term.screen.replace("\n", " ")
    finally:
        term.close()
    cmds = _events(log, "command")
    texts = [c["text"] for c in cmds]
    assert texts[:3] == ["key w: jog 2 c1 +1"] * 3
    assert "key c: toggle clearance" in texts and "key S: toggle segment-stiff 2" in texts
    assert all(c["source"] == "keyboard" and c["accepted"] for c in cmds)
    cyc = _events(log, "cycle")
    assert cyc and cyc[-1]["q_virtual"][4] == pytest.approx(1.5e-3)  # 3 x 0.5 mm, reached
    assert _events(log, "end")[0]["stop_reason"] == "QUIT"


def test_script_session_and_replay(tmp_path):
    script = tmp_path / "s.txt"
    script.write_text("0.2 jog 1 c2 +6\n0.5 enable directional 1 0 0\n0.8 enable warp\n1.0 mode balanced\n")
    log = tmp_path / "s.jsonl"
    p = subprocess.run(
        CWBC
        + [
            "control",
            "--operator",
            "script",
            "--script",
            str(script),
            "--no-realtime",
            "--quiet",
            "--json",
            "--log",
            str(log),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=ENV,
        timeout=60,
    )
    assert p.returncode == 2 or p.returncode == 0, p.stderr
    # 'enable warp' is not a command: the script is refused before anything runs
    assert p.returncode == 2 and "line 3: unknown mode 'warp'" in p.stderr
    script.write_text("0.2 jog 1 c2 +6\n0.5 enable directional 1 0 0\n0.8 set w_u=-1\n1.0 mode balanced\n")
    p = subprocess.run(
        CWBC
        + ["control", "--operator", "script:" + str(script), "--no-realtime", "--quiet", "--json", "--log", str(log)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=ENV,
        timeout=60,
    )
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    s = out["summary"]
    assert s["final_tip_error_m"] < 2e-3 and s["final_shape_error_m"] < 2e-3 and s["rejected"] == 1
    assert s["commands_outside_limits"] == 0 and s["max_command_step_m"] <= s["rate_limit_per_step_m"] + 1e-12
    assert out["motions"][0]["commands"] == ["jog 1 c2 +6"]
    r = subprocess.run(
        CWBC + ["replay", str(log), "--out", str(tmp_path / "rp"), "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=ENV,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    stats = json.loads(r.stdout)
    names = {Path(f).name for f in stats["figures"]}
    assert names == {"errors.png", "actuation.png", "snapshots.png", "replay.gif"}
    assert (tmp_path / "rp" / "replay.gif").stat().st_size > 10_000
    assert stats["complete"] and stats["commands"] == 4 and stats["rejected"] == 1


def test_stdin_json_lines(tmp_path):
    log = tmp_path / "j.jsonl"
    lines = [
        {"cmd": "jog", "segment": 1, "axis": "c1", "steps": 8},
        {"cmd": "enable", "mode": "clearance"},
        "garbage",
        {"t": 0.6, "cmd": "enable", "mode": "segment-free", "segments": [3]},
    ]
    text = "\n".join(json.dumps(x) if isinstance(x, dict) else x for x in lines) + "\n"
    p = subprocess.run(
        CWBC + ["control", "--operator", "stdin", "--duration", "1.5", "--quiet", "--json", "--log", str(log)],
        input=text,
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=ENV,
        timeout=60,
    )
    assert p.returncode == 0, p.stderr
    cmds = _events(log, "command")
    ok = [c["text"] for c in cmds if c["accepted"]]
    assert ok == ["jog 1 c1 +8", "enable clearance", "enable segment-free 3"]
    assert [c for c in cmds if not c["accepted"]][0]["text"] == "stdin line 3"
    assert next(c for c in cmds if c["text"] == "enable segment-free 3")["t"] >= 0.6
    assert _events(log, "cycle")[-1]["modes"] == "clearance+segment-free(3)"


@pytest.mark.parametrize(
    "args, stdin, message",
    [
        (["--operator", "script"], None, "--operator script needs --script FILE"),
        (["--operator", "keyboard"], subprocess.DEVNULL, "interactive terminal"),
        (["--plant", "robot:", "--operator", "stdin"], None, "robot:PORT needs a port"),
        (["--plant", "moon"], None, "nominal, cosserat or robot:PORT"),
        (["--mode", "directional"], None, "needs arguments"),
    ],
)
def test_usage_errors(args, stdin, message):
    p = subprocess.run(
        CWBC + ["control", *args, "--quiet"], capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=60, stdin=stdin
    )
    assert p.returncode == 2 and message in p.stderr, p.stderr


def test_robot_on_the_emulator(tmp_path):
    emu = subprocess.Popen(
        CWBC + ["emulate-robot", "--link", "pty", "--duration", "30", "--lag-ms", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=ROOT,
        env=ENV,
    )
    try:
        ready, _, _ = select.select([emu.stdout], [], [], 20)
        assert ready, "emulator printed no PORT line within 20 s"
        line = emu.stdout.readline().decode().strip()
        assert line.startswith("PORT "), line
        port = line.split(" ", 1)[1]
        script = tmp_path / "r.txt"
        script.write_text("0.2 jog 2 c1 +6\n0.4 enable clearance\n")
        log = tmp_path / "r.jsonl"
        p = subprocess.run(
            CWBC
            + [
                "control",
                "--plant",
                f"robot:{port}",
                "--operator",
                "script",
                "--script",
                str(script),
                "--duration",
                "2",
                "--quiet",
                "--json",
                "--log",
                str(log),
            ],
            capture_output=True,
            text=True,
            cwd=ROOT,
            env=ENV,
            timeout=60,
        )
        assert p.returncode == 0, p.stderr + p.stdout
        s = json.loads(p.stdout)["summary"]
        assert s["hardware"]["stop_reason"] == "COMPLETED" and s["cycles"] > 30
        assert s["final_tip_error_m"] < 2e-3 and s["commands_outside_limits"] == 0
        recs = [json.loads(x) for x in log.read_text().splitlines()]
        header = next(r for r in recs if r.get("event") == "header")
        assert header["kind"] == "run-robot" and header["teleop"] is True
        assert any(r.get("event") == "teleop_header" for r in recs)
        assert [r["text"] for r in recs if r.get("event") == "command"] == ["jog 2 c1 +6", "enable clearance"]
        r = subprocess.run(
            CWBC + ["replay", str(log), "--out", str(tmp_path / "rp")],
            capture_output=True,
            text=True,
            cwd=ROOT,
            env=ENV,
            timeout=60,
        )
        assert r.returncode == 0, r.stderr
    finally:
        emu.send_signal(signal.SIGINT)
        try:
            emu.wait(5)
        except subprocess.TimeoutExpired:
            emu.kill()
            emu.wait(5)
