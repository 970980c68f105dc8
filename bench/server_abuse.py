"""``bpg bench server-abuse``: a well-behaved client at 90 Hz while each attack of issue 13 (run in
its own process) hits `bpg serve`; method: docs/benchmarks.md."""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, NamedTuple

from bpg.runtime.serve.client import PoseClient, ServerError

from . import env
from .fixtures import synthetic_recording
from .model_under_test import SHIPPED, model_record
from .report import add_options, header, out_path, table, write_run
from .server_attacks import fd_limit_preexec
from .serving import (
    HOST,
    Stream,
    count_wrong,
    launch_server,
    percentiles,
    stop_server,
    stream_lockstep,
)

GOAL_HZ = 85.0
RATE = 90.0
SECRET = b"bench-server-abuse-shared-secret"


class Scenario(NamedTuple):
    """One row of the benchmark: the attack of bench/server_attacks.py (None: the baseline), its
    keyword arguments, whether the server runs with ``--secret-file``, its descriptor cap."""

    attack: str | None
    kw: dict
    description: str
    secret: bool = False
    fd_limit: int | None = None


SCENARIOS = {
    "baseline": Scenario(None, {}, "no attack"),
    "non_reader": Scenario("non_reader", {"connections": 18}, "8: 18 connections pipelining "
                           "pose requests, never reading a reply (reconnecting when closed)"),
    "trickler": Scenario("trickler", {"connections": 18, "interval": 4.0, "handshake": False},
                         "8: 18 connections sending one byte of a frame every 4 s, no handshake "
                         "(reconnecting when closed)"),
    "slot_holder": Scenario("slot_holder", {"connections": 40}, "8: 40 silent connections (no "
                            "handshake), refilled as they are closed"),
    "session_filler": Scenario("session_filler", {"connections": 8}, "8: 8 connections taking "
                               "sessions and keeping them at 1.9 frames/s, no --secret"),
    "session_filler_secret": Scenario("session_filler", {"connections": 8}, "8: the same "
                                      "against `--secret-file` (the attacker lacks it)", True),
    "flood": Scenario("flood", {"connections": 2}, "9: 2 connections pipelining STATS and pose "
                      "requests as fast as answered"),
    "takeover": Scenario("takeover", {}, "10: guessed 128-bit tokens, v1 frames naming 32-bit "
                         "ids, STATS"),
    "descriptors": Scenario("descriptors", {"connections": 200}, "11: 200 held connections "
                            "against a server capped at 24 descriptors (RLIMIT_NOFILE; it uses "
                            "12 idle), so accept() fails with EMFILE", fd_limit=24),
    "port_thief": Scenario("port_thief", {}, "12: bind/listen on the server's port with "
                           "SO_REUSEPORT or SO_REUSEADDR"),
}


class _AttackProcess:
    """One attack of bench/server_attacks.py in its own process (its own interpreter lock)."""

    def __init__(self, name: str, port: int, kw: dict, max_s: float) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "bpg.bench.server_attacks", name, "--port", str(port),
             "--max-s", str(max_s), "--kw", json.dumps(kw)], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        self.proc.stdout.readline()  # "started"

    def stop(self) -> dict[str, Any]:
        try:
            out, err = self.proc.communicate(input="", timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
        try:
            return json.loads(out.strip().splitlines()[-1])
        except (ValueError, IndexError):
            return {"counts": {"attack process failed": 1, "stderr": err[-300:]}}


def _start_server(model: Path, workers: int, secret_file: Path | None = None,
                  fd_limit: int | None = None) -> tuple[subprocess.Popen, int]:
    return launch_server(model, max_sessions=8, idle_timeout=10, workers=workers,
                         secret_file=secret_file,
                         preexec_fn=fd_limit_preexec(fd_limit) if fd_limit else None)


def _newcomer(port: int, secret: bytes | None) -> str:
    try:
        with PoseClient(HOST, port, secret=secret, timeout=5.0) as c:
            c.estimate(1.0, synthetic_recording(1, RATE, 0.0)[1][0])
        return "served"
    except ServerError as e:
        return f"refused: {e}"
    except (OSError, ConnectionError) as e:
        return f"failed: {e}"


def run_scenario(name: str, model: Path, workers: int, duration: float, ref_est,
                 tmp: Path) -> dict[str, Any]:
    scenario = SCENARIOS[name]
    secret_file = tmp / "secret" if scenario.secret else None
    if secret_file is not None:
        secret_file.write_bytes(SECRET)
    secret = SECRET if scenario.secret else None
    n = int(round(duration * RATE))
    t, poses = synthetic_recording(n, RATE, phase=0.3)
    proc, port = _start_server(model, workers, secret_file, scenario.fd_limit)
    out: dict[str, Any] = {"scenario": name, "workers": workers,
                           "attack": scenario.description}
    attack, good = None, Stream()
    good_thread = threading.Thread(target=stream_lockstep, args=(port, t, poses, RATE),
                                   kwargs={"secret": secret, "out": good}, daemon=True)
    try:
        good_thread.start()
        time.sleep(0.3)  # the good client streams first, then the attack joins
        if scenario.attack is not None:
            attack = _AttackProcess(scenario.attack, port, scenario.kw, duration + 30.0)
        time.sleep(min(duration / 2, 3.0))
        out["newcomer_during_attack"] = _newcomer(port, secret)
        good_thread.join(duration + 60)
        out["attack_saw"] = attack.stop()["counts"] if attack is not None else {}
        attack = None
        out["server_running_after"] = proc.poll() is None
        out["newcomer_after_attack"] = _newcomer(port, secret)
    finally:
        if attack is not None:
            attack.stop()
        stdout, stderr = stop_server(proc)
    ref = ref_est.estimate_sequence(t, poses[:, 0], poses[:, 1], poses[:, 2])
    rtt = good.rtt_us
    got = len(good.replies)
    out.update({
        "frames": n, "replies": got, "dropped": n - got,
        "wrong": count_wrong(good.replies, ref), "errors": good.errors[:10],
        "achieved_hz": round(got / good.wall, 2) if good.wall > 0 else 0.0,
        "rtt_us": {**percentiles(rtt, (50, 99)), "max": max(rtt) if rtt else None},
        "server_exit_code": proc.returncode,
        "server_counters": [ln.strip() for ln in stdout.splitlines()
                            if "notices" in ln or "accept errors" in ln
                            or ("rejects" in ln and "uptime" in ln)],
        "server_report_tail": stdout.strip().splitlines()[-12:],
        "server_stderr_tail": [ln for ln in stderr.strip().splitlines() if ln][-4:],
    })
    out["goal_met"] = bool(out["achieved_hz"] >= GOAL_HZ and out["wrong"] == 0
                           and out["dropped"] == 0 and out["server_running_after"]
                           and out["server_exit_code"] == 0)
    return out


_SEPARATE = """
import sys
from bpg.runtime.estimator import PoseEstimator
def rss():
    return int(open('/proc/self/status').read().split('VmRSS:')[1].split()[0])
keep = [PoseEstimator(sys.argv[1])]
r1 = rss()
keep += [PoseEstimator(sys.argv[1]) for _ in range(8)]
print((rss() - r1) / 8)
"""


def measure_memory(model: Path, sessions: int = 8) -> dict[str, Any]:
    """RSS growth per session of a running server (shared model), and per separately
    loaded PoseEstimator (each with its own onnxruntime session), in KiB."""
    if not Path("/proc/self/status").exists():
        return {"note": "needs Linux /proc"}
    proc, port = _start_server(model, 1)
    try:
        time.sleep(0.5)
        before = env.rss_bytes(proc.pid) // 1024
        t, poses = synthetic_recording(60, RATE, 0.0)
        clients = [PoseClient(HOST, port) for _ in range(sessions)]
        for c in clients:
            for i in range(len(t)):
                c.estimate(float(t[i]), poses[i])
        after = env.rss_bytes(proc.pid) // 1024
        for c in clients:
            c.close()
    finally:
        stop_server(proc)
    r = subprocess.run([sys.executable, "-c", _SEPARATE, str(model)], capture_output=True,
                       text=True, timeout=300)
    separate = float(r.stdout.strip()) if r.returncode == 0 and r.stdout.strip() else None
    return {"sessions": sessions, "server_rss_kib_before": before,
            "server_rss_kib_after": after,
            "per_session_kib_shared_model": round((after - before) / sessions, 1),
            "per_estimator_kib_own_model": separate}


def _short(outcome: str) -> str:
    """'served', or 'refused (CODE)' / 'failed' for the table."""
    m = re.search(r"server (?:error|notice) (\w+)", outcome)
    return outcome.split(":")[0] + (f" ({m.group(1)})" if m else "")


def _rtt_ms(rt: dict[str, float | None]) -> str:
    if rt["p50"] is None:
        return "-"
    return f"{rt['p50'] / 1000:.1f} / {rt['p99'] / 1000:.1f} / {rt['max'] / 1000:.1f}"


def markdown(r: dict[str, Any]) -> str:
    """server_abuse.md: the newest run."""
    lines = [
        "# `bpg serve` under attack (issue 13, attacks 8-12)", "",
        *header(r, f"Run {r['date']}"),
        f"- model: `{r['model']}` ({r['model_source']}, sha256 {r['model_sha256'][:16]}...)",
        f"- good client: one session, lock-step, {RATE:g} Hz for {r['duration_s']:g} s per "
        "scenario, every reply checked against `estimate_sequence`; `bpg serve "
        "--max-sessions 8 --idle-timeout 10` (frame timeout 2 s, handshake timeout 5 s)",
        f"- goal: >= {GOAL_HZ:g} Hz, 0 wrong, 0 dropped, server running and exit code 0", "",
    ]
    if r.get("note"):
        lines += [r["note"], ""]
    lines += table(["workers", "scenario", "good Hz", "dropped", "wrong",
                    "rtt p50 / p99 / max ms", "newcomer during / after", "server ok", "goal"],
                   [[s["workers"], s["scenario"], f"{s['achieved_hz']:.1f}", s["dropped"],
                     s["wrong"], _rtt_ms(s["rtt_us"]),
                     " / ".join(_short(s.get(k, "?"))
                                for k in ("newcomer_during_attack", "newcomer_after_attack")),
                     "yes" if s["server_running_after"] and s["server_exit_code"] == 0 else "NO",
                     "met" if s["goal_met"] else "**missed**"] for s in r["scenarios"]])
    lines += ["", "Scenarios:", ""]
    lines += [f"- `{k}`: {v.description}" for k, v in SCENARIOS.items()]
    lines += ["", "What each attack saw (counts from the attacking side):", ""]
    for s in r["scenarios"]:
        if s["attack_saw"]:
            lines.append(f"- {s['workers']} worker(s), `{s['scenario']}`: "
                         + ", ".join(f"{k} {v}" for k, v in s["attack_saw"].items()))
    lines += ["", "What the server counted (from its shutdown report; per worker, then total):", ""]
    for s in r["scenarios"]:
        if s["scenario"] != "baseline" and s.get("server_counters"):
            lines.append(f"- {s['workers']} worker(s), `{s['scenario']}`: "
                         + "; ".join(s["server_counters"]))
    errs = [s for s in r["scenarios"] if s["errors"]]
    if errs:
        lines += ["", "Good-client errors:", ""]
        lines += [f"- {s['workers']} worker(s), `{s['scenario']}`: {s['errors'][:3]}"
                  for s in errs]
    mem = r.get("memory")
    if mem and "per_session_kib_shared_model" in mem:
        lines += ["", "Memory per session (RSS growth, KiB): "
                  f"{mem['per_session_kib_shared_model']} per session of a running server "
                  f"({mem['sessions']} sessions, 60 frames each, one shared model), against "
                  f"{mem['per_estimator_kib_own_model']} per separately loaded "
                  "`PoseEstimator` (its own onnxruntime session: what every preloaded "
                  "session cost before)."]
    lines.append("")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=8.0,
                        help="seconds of good-client streaming per scenario (default 8)")
    parser.add_argument("--workers", default="1,2", help="worker counts (default 1,2)")
    parser.add_argument("--attacks", default="all",
                        help=f"comma list of scenarios (default all: {', '.join(SCENARIOS)})")
    parser.add_argument("--no-memory", action="store_true", help="skip the memory measurement")
    add_options(parser, "model", "note", model={"type": Path, "help": "ONNX model (default: "
                                                "the shipped one)"})
    parser.add_argument("--name", default="server_abuse")


def run(args: argparse.Namespace) -> int:
    from bpg.runtime.estimator import PoseEstimator

    names = list(SCENARIOS) if args.attacks == "all" else args.attacks.split(",")
    bad = [n for n in names if n not in SCENARIOS]
    if bad or not 0.5 <= args.duration <= 300:
        print(f"bpg bench server-abuse: unknown scenarios {bad} or --duration outside "
              "[0.5, 300]", file=sys.stderr)
        return 2
    try:
        workers = [int(w) for w in args.workers.split(",")]
    except ValueError:
        print("bpg bench server-abuse: --workers is a comma list of integers", file=sys.stderr)
        return 2
    model = Path(args.model) if args.model else SHIPPED["shipped"]
    result: dict[str, Any] = {
        **env.describe_run(args.command_line), "duration_s": args.duration, "note": args.note,
        **model_record(model, "given" if args.model else "shipped"), "scenarios": []}
    ref_est = PoseEstimator(model)
    with tempfile.TemporaryDirectory() as tmp:
        for w in workers:
            for name in names:
                print(f"bpg bench server-abuse: {w} worker(s), {name} ...", flush=True)
                result["scenarios"].append(run_scenario(name, model, w, args.duration, ref_est,
                                                        Path(tmp)))
    if not args.no_memory:
        result["memory"] = measure_memory(model)
    result["loadavg_after"] = env.load_average()
    result["all_goals_met"] = all(s["goal_met"] for s in result["scenarios"])
    md, _ = write_run(out_path(args.out), args.name, result, lambda d: markdown(d["runs"][-1]))
    print(md.read_text())
    return 0 if result["all_goals_met"] else 1
