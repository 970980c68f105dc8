"""``bpg bench server-load``: N lock-step clients at R Hz against `bpg serve`, every reply
checked against ``estimate_sequence``; docs/benchmarks.md."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from bpg.runtime.serve.client import PoseClient

from . import env
from .fixtures import synthetic_recording
from .model_under_test import TINY_SOURCE, resolve_model
from .report import add_options, header, out_path, table, write_run
from .serving import HOST, LockstepClients
from .timing import percentiles

MAX_CLIENTS, MAX_DURATION, MAX_RATE = 64, 600.0, 1000.0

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


def run_load(clients: int = 8, rate: float = 90.0, duration: float = 60.0,
             model: Path | None = None, workers: int = 1) -> dict:
    """Run the load test; returns its results record (without the run description)."""
    if not (1 <= clients <= MAX_CLIENTS and 0 < rate <= MAX_RATE
            and 0 < duration <= MAX_DURATION):
        raise ValueError(f"need 1 <= clients <= {MAX_CLIENTS}, 0 < rate <= {MAX_RATE}, "
                         f"0 < duration <= {MAX_DURATION}")
    if not 1 <= workers <= 64:
        raise ValueError("need 1 <= workers <= 64")
    model, info = resolve_model(model)
    n = int(round(duration * rate))
    recordings = [synthetic_recording(n, rate, phase=0.7 * k) for k in range(clients)]
    # each worker may hold every session: the kernel's split of connections is not even
    options = ["--max-sessions", str(clients), "--idle-timeout", "30", "--workers", str(workers)]
    with LockstepClients(Path(model), options, recordings, rate) as run:
        run.join(duration + 60)
        with PoseClient(HOST, run.port) as c:
            stats = c.stats()
    info["server_exit_code"] = run.proc.returncode
    info["server_report"] = run.stdout.strip()
    from bpg.runtime.estimator import PoseEstimator

    est, streams = PoseEstimator(model), run.streams
    got = sum(len(s.replies) for s in streams)
    tl = stats.total_latency
    info.update({
        "params": {"clients": clients, "rate_hz": rate, "duration_s": duration,
                   "frames_per_client": n, "transport": "TCP loopback, TCP_NODELAY",
                   "verified_against_estimate_sequence": True, "server_workers": workers},
        "frames_expected": clients * n, "sent": sum(s.sent for s in streams), "replies": got,
        "dropped": clients * n - got, "wrong": sum(s.wrong(est) for s in streams),
        "errors": [e for s in streams for e in s.errors][:20],
        "late_ticks": sum(s.late for s in streams), "wall_s": round(run.wall, 2),
        # each client's replies over its own stream time (first frame to last reply): the
        # clients' 0.2 s head start is not the server's (before 2026-12-17: over run.wall)
        "achieved_hz_per_client": _mean_rate(streams),
        "rtt_us": run.rtt_summary((50, 90, 99, 99.9)),
        "rtt_us_per_client": [{"client": k, **percentiles(s.rtt_us, (50, 99))}
                              for k, s in enumerate(streams)],
        "server_processing_us": {"p50": tl.p50, "p90": tl.p90, "p99": tl.p99, "max": tl.max,
                                 "frames": stats.total_frames, "rejects": stats.total_rejects},
    })
    if workers != 1:  # the STATS above came from whichever worker took that connection
        total, per = parse_workers_report(info["server_report"])
        info["stats_reply_one_worker"] = info["server_processing_us"]
        info["per_worker"] = per
        if total is not None:
            info["server_processing_us"] = {**total, "source": "shutdown report, all workers"}
    return info


def _mean_rate(streams) -> float | None:
    """Mean over clients of replies / the client's own stream time (None: none streamed)."""
    rates = [len(s.replies) / s.wall for s in streams if s.wall > 0]
    return round(sum(rates) / len(rates), 2) if rates else None


def markdown(r: dict) -> str:
    """server.md: the newest run."""
    p, rt, sp = r["params"], r["rtt_us"], r["server_processing_us"]
    many = p.get("server_workers", 1) != 1
    lines = ["# `bpg serve` load test", "", *header(r, f"Run {r['date']}"),
             f"- model: `{r['model']}` ({r['model_source']}, sha256 {r['model_sha256'][:16]}...)"]
    if r["model_source"] == TINY_SOURCE:
        lines += ["", "**This run used the tiny random test model** (one MatMul): the figures "
                  "measure the server, the wire and the estimator's pre/post-processing, not "
                  "the real network's inference time."]
    if r.get("model_note"):
        lines[-1] += f" -- {r['model_note']}"
    lines += [
        "",
        f"- load: {p['clients']} clients x {p['rate_hz']:g} Hz x {p['duration_s']:g} s, "
        f"{p['transport']}, one lock-step client thread per session in one process",
        f"- server: `bpg serve --workers {p['server_workers']}`"
        + (" (worker processes accepting on one listening socket; frames per worker "
           + ", ".join(f"{w['frames']}" for w in r.get("per_worker", [])) + ")"
           if many else " (one process, one event loop)"),
        f"- frames expected {r['frames_expected']}, sent {r['sent']}, replies {r['replies']}, "
        f"**dropped {r['dropped']}, wrong {r['wrong']}** (checked against "
        f"estimate_sequence: {p['verified_against_estimate_sequence']}), errors "
        f"{len(r['errors'])}, late ticks {r['late_ticks']}",
        f"- achieved rate per client {r['achieved_hz_per_client']} Hz (replies over the client's "
        f"own stream time), run {r['wall_s']} s"
        + (f" (**saturated**: {p['rate_hz']:g} Hz requested; the lock-step clients wait for "
           "the server, nothing is dropped)"
           if r["achieved_hz_per_client"] < 0.95 * p["rate_hz"] else ""), "",
        *table(["microseconds", "p50", "p90", "p99", "p99.9", "max"],
               [["round trip (client)", *(f"{rt[k]:.0f}" for k in ("p50", "p90", "p99", "p99.9",
                                                                     "max"))],
                ["server processing", *(f"{sp[k]:.0f}" for k in ("p50", "p90", "p99")), "-",
                 f"{sp['max']:.0f}"]]), "",
        "Server processing = request decoded to estimate done (PoseEstimator.step), "
        "over all the server's frames (running histogram, within 1 %)"
        + (" of each worker, all workers together (from the shutdown report)" if many else "")
        + ". Round trip includes the client's own Python.", "",
        *([r["note"], ""] if r.get("note") else []),
        "Server's shutdown report:", "", "```text", r["server_report"], "```", ""]
    return "\n".join(lines)


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--rate", type=float, default=90.0)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--model-note", default="", help="what the model is, for the results")
    ap.add_argument("--workers", type=int, default=1,
                    help="`bpg serve --workers` of the server started (default 1)")
    add_options(ap, "model", "note", model={"type": Path})
    ap.add_argument("--name", default="server", help="results file stem (default server)")


def run(args: argparse.Namespace) -> int:
    desc = env.describe_run(args.command_line)
    try:
        r = run_load(args.clients, args.rate, args.duration, args.model, args.workers)
    except ValueError as e:
        raise SystemExit(f"bpg bench server-load: {e}") from None
    rec = {**desc, **r, "model_note": args.model_note, "note": args.note}
    md, _ = write_run(out_path(args.out), args.name, rec, lambda d: markdown(d["runs"][-1]))
    print(md.read_text())
    return 0 if r["dropped"] == 0 and r["wrong"] == 0 and not r["errors"] else 1
