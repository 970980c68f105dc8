"""Load test of `bpg serve` on loopback: N clients streaming at R Hz for D seconds.

    python -m bpg.bench.server_load --clients 8 --rate 90 --duration 60 [--model M] [--workers N]

Starts `bpg serve` as a subprocess (its own process, as an app would see it), runs one
lock-step client thread per session, each streaming its own synthetic 3-device recording,
and measures the round trip (send to reply received) per frame. Every reply is checked:
sequence number, session id and timestamp echo, and, after the run, its values against
``PoseEstimator.estimate_sequence`` on the same recording (so a reply from the wrong
session or a stale window counts as wrong). Writes ``server.md`` and ``server.json``.

``--workers N`` is passed to `bpg serve` (N processes on one listening socket); the server
processing figures are then the total over all workers, from the server's shutdown report
(a STATS request answers for one worker only).

Without ``--model`` it uses ``runtime/assets/bpg_edge.onnx`` if present, else writes the tiny
random test model (bench/tiny_model.py) and says so in the results.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from bpg.runtime import default_model_path
from bpg.runtime.serve import wire
from bpg.runtime.serve.client import PoseClient, ServerError

REPO = Path(__file__).resolve().parents[1]
REAL_MODEL = default_model_path()
MAX_CLIENTS, MAX_DURATION, MAX_RATE = 64, 600.0, 1000.0
ATOL = 2e-5


def synthetic_recording(n: int, rate: float, phase: float) -> tuple[np.ndarray, np.ndarray]:
    """(t (n,), poses (n, 3, 7) float32): a user turning in place and swinging the arms."""
    t = np.arange(n) / rate + 1.0
    yaw = 0.4 * np.sin(0.5 * t + phase)
    swing = 0.3 * np.sin(2.0 * t + phase)
    poses = np.zeros((n, 3, 7), np.float32)
    poses[:, 0, :3] = np.stack([0.1 * np.sin(t + phase), 1.6 + 0.02 * np.sin(3 * t),
                                0.1 * np.cos(t + phase)], -1)
    poses[:, 0, 3], poses[:, 0, 5] = np.cos(yaw / 2), np.sin(yaw / 2)
    for d, side in ((1, 1.0), (2, -1.0)):
        poses[:, d, 0] = poses[:, 0, 0] + side * 0.25
        poses[:, d, 1] = 1.0 + 0.1 * side * swing
        poses[:, d, 2] = poses[:, 0, 2] + 0.2 + side * swing * 0.2
        poses[:, d, 3], poses[:, d, 4] = np.cos(swing / 2), np.sin(side * swing / 2)
    return t, poses


@dataclass
class ClientResult:
    session_id: int
    sent: int = 0
    replies: list = field(default_factory=list)
    rtt_us: list = field(default_factory=list)
    late: int = 0  # ticks sent more than one period late
    errors: list = field(default_factory=list)


def _client(host: str, port: int, sid: int, t: np.ndarray, poses: np.ndarray, rate: float,
            start_at: float, res: ClientResult) -> None:
    try:
        with PoseClient(host, port, timeout=10.0) as c:
            period = 1.0 / rate
            for i in range(len(t)):
                due = start_at + i * period
                now = time.perf_counter()
                if due > now:
                    time.sleep(due - now)
                elif now - due > period:
                    res.late += 1
                t0 = time.perf_counter_ns()
                seq = c.send_pose(float(t[i]), poses[i], reset=(i == 0))
                res.sent += 1
                msg = c.receive()
                res.rtt_us.append((time.perf_counter_ns() - t0) / 1000.0)
                if isinstance(msg, wire.ErrorReply):
                    res.errors.append(f"frame {i}: {ServerError(msg)}")
                    continue
                ok = (isinstance(msg, wire.PoseReply) and msg.seq == seq
                      and msg.session_id == c.session_number and msg.timestamp == float(t[i]))
                res.replies.append(msg if ok else None)
    except (OSError, ConnectionError) as e:
        res.errors.append(f"connection: {e}")


def _start_server(model: Path, clients: int, workers: int = 1) -> tuple[subprocess.Popen, int]:
    # Each worker may hold every session: the kernel's split of connections is not even.
    cmd = [sys.executable, "-m", "bpg.runtime.tools.cli", "serve", "--model", str(model),
           "--port", "0", "--max-sessions", str(clients), "--idle-timeout", "30"]
    if workers != 1:
        cmd += ["--workers", str(workers)]
    return launch_server(cmd)


def launch_server(cmd: list[str], preexec_fn=None) -> tuple[subprocess.Popen, int]:
    """Start a `bpg serve` command line and wait for its "listening on HOST:PORT" line."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}, preexec_fn=preexec_fn)
    line = proc.stdout.readline()
    m = re.search(r"listening on \S+:(\d+)", line)
    if not m:
        proc.kill()
        raise RuntimeError(f"bpg serve did not start: {line!r} {proc.stderr.read()[-2000:]}")
    return proc, int(m.group(1))


_TOTAL_RE = re.compile(r"total of \d+ workers: uptime [\d.]+ s, frames (\d+), rejects (\d+)"
                       r".*\n\s+processing latency us: p50 (\S+)\s+p90 (\S+)\s+p99 (\S+)"
                       r"\s+max (\S+)")
_WORKER_RE = re.compile(r"--- worker (\d+) \(pid \d+, exit code (-?\d+)\)\n"
                        r"bpg serve: uptime [\d.]+ s, frames (\d+), rejects (\d+)")


def parse_workers_report(report: str) -> tuple[dict | None, list[dict]]:
    """(totals, per worker) from the shutdown report of `bpg serve --workers N`."""
    m = _TOTAL_RE.search(report)
    total = None if m is None else {
        "frames": int(m.group(1)), "rejects": int(m.group(2)), "p50": float(m.group(3)),
        "p90": float(m.group(4)), "p99": float(m.group(5)), "max": float(m.group(6))}
    per = [{"worker": int(w[0]), "exit_code": int(w[1]), "frames": int(w[2]),
            "rejects": int(w[3])} for w in _WORKER_RE.findall(report)]
    return total, per


def _pct(a, q) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def machine() -> dict:
    cpu = platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(),
            "loadavg_before": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


def run_load(clients: int = 8, rate: float = 90.0, duration: float = 60.0,
             model: Path | None = None, verify: bool = True, workers: int = 1) -> dict:
    """Run the load test; returns the results dict (see the module doc)."""
    if not (1 <= clients <= MAX_CLIENTS and 0 < rate <= MAX_RATE
            and 0 < duration <= MAX_DURATION):
        raise ValueError(f"need 1 <= clients <= {MAX_CLIENTS}, 0 < rate <= {MAX_RATE}, "
                         f"0 < duration <= {MAX_DURATION}")
    if not 1 <= workers <= 64:
        raise ValueError("need 1 <= workers <= 64")
    info = {"machine": machine()}
    with tempfile.TemporaryDirectory() as tmp:
        tiny = False
        if model is None:
            if REAL_MODEL.is_file():
                model = REAL_MODEL
            else:
                from bpg.bench.tiny_model import write_tiny_model

                model, tiny = write_tiny_model(Path(tmp) / "tiny.onnx"), True
        model = Path(model)
        info["model"] = {"path": str(model), "sha256": hashlib.sha256(
            model.read_bytes()).hexdigest(), "tiny_test_model": tiny}
        n = int(round(duration * rate))
        recs = [synthetic_recording(n, rate, phase=0.7 * k) for k in range(clients)]
        results = [ClientResult(session_id=1000 + k) for k in range(clients)]
        proc, port = _start_server(model, clients, workers)
        try:
            start_at = time.perf_counter() + 0.2
            threads = [threading.Thread(target=_client, args=(
                "127.0.0.1", port, r.session_id, recs[k][0], recs[k][1], rate,
                start_at + k / (rate * clients), r)) for k, r in enumerate(results)]
            wall0 = time.perf_counter()
            for th in threads:
                th.start()
            for th in threads:
                th.join(duration + 60)
            wall = time.perf_counter() - wall0
            with PoseClient("127.0.0.1", port) as c:
                stats = c.stats()
        finally:
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=30)
        info["server_exit_code"] = proc.returncode
        info["server_report"] = out.strip()
        wrong = 0
        if verify:
            from bpg.runtime.estimator import PoseEstimator

            est = PoseEstimator(model)
            for r, (t, poses) in zip(results, recs, strict=True):
                ref = est.estimate_sequence(t, poses[:, 0], poses[:, 1], poses[:, 2])
                for i, rep in enumerate(r.replies):
                    if rep is None or not (
                            np.allclose(rep.joints, ref.joints[i], atol=ATOL)
                            and np.allclose(rep.local_quat, ref.local_quat[i], atol=ATOL)
                            and np.allclose(rep.root_trans, ref.root_trans[i], atol=ATOL)
                            and rep.flags == ref.flags[i]):
                        wrong += 1
        else:
            wrong = sum(rep is None for r in results for rep in r.replies)
    rtt = np.concatenate([np.asarray(r.rtt_us) for r in results])
    sent = sum(r.sent for r in results)
    got = sum(len(r.replies) for r in results)
    info.update({
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "params": {"clients": clients, "rate_hz": rate, "duration_s": duration,
                   "frames_per_client": n, "transport": "TCP loopback, TCP_NODELAY",
                   "verified_against_estimate_sequence": verify, "server_workers": workers},
        "frames_expected": clients * n, "sent": sent, "replies": got,
        "dropped": clients * n - got, "wrong": wrong,
        "errors": [e for r in results for e in r.errors][:20],
        "late_ticks": sum(r.late for r in results), "wall_s": round(wall, 2),
        "loadavg_after": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "achieved_hz_per_client": round(got / clients / wall, 2) if wall > 0 else None,
        "rtt_us": {"p50": _pct(rtt, 50), "p90": _pct(rtt, 90), "p99": _pct(rtt, 99),
                   "p99.9": _pct(rtt, 99.9), "max": float(rtt.max()) if len(rtt) else None},
        "rtt_us_per_client": [{"session": r.session_id, "p50": _pct(r.rtt_us, 50),
                               "p99": _pct(r.rtt_us, 99)} for r in results],
        "server_processing_us": {"p50": stats.total_latency.p50, "p90": stats.total_latency.p90,
                                 "p99": stats.total_latency.p99, "max": stats.total_latency.max,
                                 "frames": stats.total_frames, "rejects": stats.total_rejects},
    })
    if workers != 1:  # the STATS above came from whichever worker took that connection
        total, per = parse_workers_report(info["server_report"])
        info["stats_reply_one_worker"] = info["server_processing_us"]
        info["per_worker"] = per
        if total is not None:
            info["server_processing_us"] = {
                "p50": total["p50"], "p90": total["p90"], "p99": total["p99"],
                "max": total["max"], "frames": total["frames"], "rejects": total["rejects"],
                "source": "shutdown report, all workers"}
    return info


def to_markdown(r: dict, command: str) -> str:
    m, p = r["machine"], r["params"]
    model_line = (f"`{r['model']['path']}` (sha256 {r['model']['sha256'][:16]}...)")
    if r["model"]["tiny_test_model"]:
        model_line += ("\n\n**This run used the tiny random test model** (bench/tiny_model.py, "
                       "one MatMul): runtime/assets/bpg_edge.onnx did not exist yet. The "
                       "figures measure the server, the wire and the estimator's numpy "
                       "pre/post-processing, not the real network's inference time.")
    if r["model"].get("note"):
        model_line += f" -- {r['model']['note']}"
    rt, sp = r["rtt_us"], r["server_processing_us"]
    lines = [
        "# `bpg serve` load test", "",
        f"- command: `{command}`",
        f"- date: {r['date']}",
        f"- machine: {m['cpu']}, {m['cores']} cores ({m['platform']}, Python {m['python']}); "
        f"load average before the run {m['loadavg_before']} (cores shared with other jobs)",
        f"- model: {model_line}", "",
        f"- load: {p['clients']} clients x {p['rate_hz']:g} Hz x {p['duration_s']:g} s, "
        f"{p['transport']}, one lock-step client thread per session in one process",
        f"- server: `bpg serve --workers {p.get('server_workers', 1)}`"
        + (" (worker processes accepting on one listening socket; frames per worker "
           + ", ".join(f"{w['frames']}" for w in r.get("per_worker", [])) + ")"
           if p.get("server_workers", 1) != 1 else " (one process, one event loop)"),
        f"- frames expected {r['frames_expected']}, sent {r['sent']}, replies {r['replies']}, "
        f"**dropped {r['dropped']}, wrong {r['wrong']}** (checked against "
        f"estimate_sequence: {p['verified_against_estimate_sequence']}), errors "
        f"{len(r['errors'])}, late ticks {r['late_ticks']}",
        f"- achieved rate per client {r['achieved_hz_per_client']} Hz over {r['wall_s']} s"
        + (f" (**saturated**: {p['rate_hz']:g} Hz requested; the lock-step clients wait for "
           "the server, nothing is dropped)"
           if r["achieved_hz_per_client"] < 0.95 * p["rate_hz"] else "")
        + f"; load average after {r['loadavg_after']}", "",
        "| microseconds | p50 | p90 | p99 | p99.9 | max |", "|---|---|---|---|---|---|",
        f"| round trip (client) | {rt['p50']:.0f} | {rt['p90']:.0f} | {rt['p99']:.0f} | "
        f"{rt['p99.9']:.0f} | {rt['max']:.0f} |",
        f"| server processing | {sp['p50']:.0f} | {sp['p90']:.0f} | {sp['p99']:.0f} | - | "
        f"{sp['max']:.0f} |", "",
        "Server processing = request decoded to estimate done (PoseEstimator.step), "
        "over all the server's frames (running histogram, within 1 %)"
        + (" of each worker, all workers together (from the shutdown report)"
           if p.get("server_workers", 1) != 1 else "")
        + ". Round trip includes the client's own Python.", "",
        *([r["note"], ""] if r.get("note") else []),
        "Server's shutdown report:", "", "```text", r["server_report"], "```", "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bpg.bench.server_load", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--rate", type=float, default=90.0)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--model-note", default="", help="what the model is, for the results")
    ap.add_argument("--workers", type=int, default=1,
                    help="`bpg serve --workers` of the server started (default 1)")
    ap.add_argument("--note", default="", help="a paragraph for the results (e.g. other runs)")
    ap.add_argument("--no-verify", action="store_true", help="skip the estimate_sequence check")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results",
                    help="folder for the results")
    ap.add_argument("--name", default="server", help="results file stem (default server)")
    args = ap.parse_args(argv)
    command = "python -m bpg.bench.server_load " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
    try:
        r = run_load(args.clients, args.rate, args.duration, args.model, not args.no_verify,
                     args.workers)
    except ValueError as e:
        ap.error(str(e))
    r["command"] = command
    r["model"]["note"] = args.model_note
    r["note"] = args.note
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.json").write_text(json.dumps(r, indent=2) + "\n")
    (args.out / f"{args.name}.md").write_text(to_markdown(r, command))
    print(to_markdown(r, command))
    return 0 if r["dropped"] == 0 and r["wrong"] == 0 and not r["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())
