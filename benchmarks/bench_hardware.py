"""Hardware loop benchmark: MPPI at the paper's settings (K = 1000, T = 10) driving the emulator.

The emulator runs in its own process (as a robot would), on a pty.  For each setting it prints
the achieved loop rate, controller time, SET->ACK round trip, STATE->SET latency and the tip
error, next to a simulation of the same controller on the same reference (nominal plant, same
control period).

    .venv/bin/python benchmarks/bench_hardware.py                 # 100 Hz, lag 0 and 20 ms
    .venv/bin/python benchmarks/bench_hardware.py --rates 100,200,400 --duration 6 --json out.json

Timings depend on the machine's load (the other processes on it are not ours to stop); the
script prints the load average so a reader can judge.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cwbc import RobotSpec  # noqa: E402
from cwbc.control import MPPI, MPPIConfig  # noqa: E402
from cwbc.hardware.runner import RunConfig, make_run_reference, run_on_port  # noqa: E402
from cwbc.sim.runner import SimConfig, run_trial  # noqa: E402
from cwbc.sim.scenarios import TrialSetup  # noqa: E402


def emulator(lag_ms: float, extra: list[str]) -> tuple[subprocess.Popen, str]:
    cmd = [
        sys.executable,
        "-m",
        "cwbc_cli.main",
        "emulate-robot",
        "--link",
        "pty",
        "--lag-ms",
        str(lag_ms),
        "--duration",
        "600",
        *extra,
    ]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}
    )
    ready, _, _ = select.select([proc.stdout], [], [], 30)
    if not ready:
        proc.kill()
        raise RuntimeError("emulator did not start")
    return proc, proc.stdout.readline().decode().split()[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rates", default="100", help="control rates to try, Hz (comma-separated)")
    ap.add_argument("--lags", default="0,20", help="emulator actuator time constants, ms")
    ap.add_argument("--duration", type=float, default=6.0)
    ap.add_argument("--seeds", default="0,1,2", help="circle references (radius drawn from the seed)")
    ap.add_argument("--max-rate", type=float, default=0.05, help="host rate limit, m/s")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    spec = RobotSpec.default()
    rows = []
    print(f"load average {os.getloadavg()}, {os.cpu_count()} CPUs")
    hdr = (
        "rate Hz",
        "lag ms",
        "seed",
        "achieved Hz",
        "overruns",
        "ctrl med/p95 ms",
        "ack med/p95 ms",
        "state->set med/p95 ms",
        "hw RMSE mm",
        "hw ss mean mm",
        "sim RMSE mm",
        "sim ss mean mm",
    )
    print(" | ".join(hdr))
    for rate in [float(r) for r in args.rates.split(",")]:
        for lag in [float(x) for x in args.lags.split(",")]:
            proc, port = emulator(lag, [])
            try:
                for seed in [int(s) for s in args.seeds.split(",")]:
                    ref = make_run_reference("circle", seed=seed, duration=args.duration)
                    ctrl = MPPI(spec, config=MPPIConfig(dt=1 / rate))
                    res = run_on_port(port, spec, ctrl, ref, RunConfig(rate_hz=rate, max_rate=args.max_rate))
                    s = res.stats
                    sim = run_trial(
                        spec,
                        TrialSetup(scenario="circle", reference=ref, q0=np.zeros(spec.nq), duration=args.duration),
                        MPPI(spec, config=MPPIConfig(dt=1 / rate)),
                        config=SimConfig(dt=1 / rate, check_reachability=False),
                    ).metrics
                    row = {
                        "rate_hz": rate,
                        "lag_ms": lag,
                        "seed": seed,
                        "stop": res.stop_reason,
                        "achieved_hz": s.get("loop_rate_hz"),
                        "overruns": s.get("overruns"),
                        "controller_ms": s.get("controller_ms"),
                        "ack_rtt_ms": s.get("ack_rtt_ms"),
                        "sense_to_set_ms": s.get("sense_to_set_ms"),
                        "hw_tip_rmse_mm": s.get("tip_rmse_mm"),
                        "hw_tip_ss_mean_mm": s.get("tip_ss_mean_mm"),
                        "sim_tip_rmse_mm": sim["tip_rmse_m"] * 1e3,
                        "sim_tip_ss_mean_mm": sim["tip_ss_mean_m"] * 1e3,
                        "radius_m": ref.params["r"],
                    }
                    rows.append(row)
                    f = lambda d: f"{d['median']:.2f}/{d['p95']:.2f}" if d and d.get("n") else "-"  # noqa: E731
                    print(
                        f"{rate:g} | {lag:g} | {seed} | {row['achieved_hz']:.1f} | {row['overruns']} | {f(row['controller_ms'])} | "
                        f"{f(row['ack_rtt_ms'])} | {f(row['sense_to_set_ms'])} | {row['hw_tip_rmse_mm']:.2f} | "
                        f"{row['hw_tip_ss_mean_mm']:.3f} | {row['sim_tip_rmse_mm']:.2f} | {row['sim_tip_ss_mean_mm']:.3f}"
                        + ("" if res.stop_reason == "COMPLETED" else f"  [{res.stop_reason}: {res.message}]"),
                        flush=True,
                    )
            finally:
                proc.terminate()
                proc.wait(10)
    if args.json:
        from cwbc.io import write_text_atomic

        write_text_atomic(args.json, json.dumps({"loadavg": os.getloadavg(), "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
