"""``bench/results/reliability.md`` and ``.json``: the newest soak, fuzz, tracking-loss and
install-size runs, each under the common run header of bench/report.py."""

from __future__ import annotations

from typing import Any

from .report import fmt, header, table


def _soak(rec: dict[str, Any], run: str) -> list[str]:
    return [f"- model: {rec['model']} ({rec['model_source']}); stream {rec['stream']}; "
            f"{rec['frames']:,} frames, {rec['threads']} thread(s), "
            f"pinned to {rec['pinned_to']}; "
            f"wall {rec['duration_s']:.0f} s; torch imported in the soak process: "
            f"{rec['torch_imported']}", "",
            *table(["run", "RSS before load", "after load", "after 2000-frame warm-up",
                    "after N frames", "growth after warm-up", "growth after load", "< 1 MB"],
                   [[run, *(f"{rec[k] / 2**20:.1f} MiB" for k in (
                       "rss_before_load", "rss_after_load", "rss_after_warmup", "rss_end")),
                     *(f"{rec[k] / 1024:.0f} KiB" for k in (
                         "growth_after_warmup_bytes", "growth_after_load_bytes")),
                     "yes" if rec["growth_ok"] else "**no**"]]), "",
            *table(["run", "slice (frames)", "p50 µs", "p95 µs", "p99 µs", "max µs",
                    "thread CPU p50 µs"],
                   [[run, f"{s['frames'][0]:,}–{s['frames'][1]:,}",
                     *(f"{s[k]:.0f}" for k in ("p50_us", "p95_us", "p99_us", "max_us",
                                               "thread_cpu_p50_us"))]
                    for s in rec["slices"]])]


def _fuzz(rec: dict[str, Any], run: str) -> list[str]:
    tot = rec["totals"]
    lines = [f"- model: {rec['model']} ({rec['model_source']}); wall {rec['duration_s']:.0f} s",
             f"- totals: {tot['cases']:,} cases, **{tot['crashes']} crashes** (untyped exceptions "
             f"or dead processes), **{tot['non_finite']} non-finite poses/values**", "",
             *table(["run", "target", "cases", "outcome counts", "failures"],
                    [[run, r["target"], f"{r['cases']:,}",
                      ", ".join(f"{k}: {v}" for k, v in sorted(r["outcomes"].items())),
                      r["num_failures"]] for r in rec["results"]])]
    fails = [(r["target"], f) for r in rec["results"] for f in r["failures"]]
    if fails:
        lines += ["", "First failures (the full list is in reliability.json):", ""]
        seen = set()
        for target, f in fails:
            key = (target, f.get("outcome"), f.get("mutation"), str(f.get("error"))[:60])
            if key in seen:
                continue
            seen.add(key)
            lines.append(f"- {target} case {f.get('case')}: {f.get('outcome', '')} "
                         f"({f.get('mutation') or ', '.join(f.get('broken', []))}): "
                         f"`{str(f.get('error'))[:160]}`")
            if len(seen) >= 10:
                break
    return lines


def _tracking(rec: dict[str, Any], run: str) -> list[str]:
    return [f"- model: {rec['model']} ({rec['model_source']}); {len(rec['sequences'])} test "
            f"sequences; MPJPE in cm over 22 joints; recovery = within 10 % (+0.1 cm) of the "
            "no-loss error for the rest of a 3 s horizon", "",
            *(["**Random-weight model: the MPJPE values only exercise the mechanism; they say "
                "nothing about accuracy. Rerun with the trained shipped model.**", ""]
              if "random" in (rec.get("model_meta") or {}).get("training_data", "") else []),
            *table(["run", "lost", "side", "seqs", "MPJPE during (no-loss)",
                    "MPJPE 1 s after (no-loss)", "frames to recover median / max",
                    "not recovered"],
                   [[run, f"{s['duration_s']} s", s["side"], s["sequences"],
                     f"{s['mpjpe_during']:.2f} ({s['ref_during']:.2f})",
                     f"{s['mpjpe_after_1s']:.2f} ({s['ref_after_1s']:.2f})",
                     f"{fmt(s['recover_frames_median'], 0)} / {fmt(s['recover_frames_max'])} "
                     f"(at {s['fps']:g} fps)", s["not_recovered"]] for s in rec["summary"]])]


def _install(rec: dict[str, Any], run: str) -> list[str]:
    mb = {k: rec[k] / 1e6 for k in ("bpg_runtime_dir_bytes", "bare_venv_bytes", "total_bytes")}
    return [f"- method: {rec['method']}", "", *table(
        ["run", "component", "version", "MB"],
        [*([run, d["name"], d["version"], f"{d['bytes'] / 1e6:.1f}"]
           for d in rec["distributions"]),
         [run, "bpg runtime/ (code + assets)", "–", f"{mb['bpg_runtime_dir_bytes']:.2f}"],
         [run, "bare venv (--without-pip)", "–", f"{mb['bare_venv_bytes']:.2f}"],
         [run, "**total**", "–", f"**{mb['total_bytes']:.1f}**"]])]


#: kind -> (section title, its lines after the run header)
RENDER = {"soak": ("Soak", _soak), "fuzz": ("Fuzz", _fuzz),
          "tracking_loss": ("Tracking loss", _tracking), "install_size": ("Install size", _install)}


def reliability_markdown(data: dict[str, list[dict[str, Any]]]) -> str:
    lines = ["# Reliability results", "",
             "Generated by `bpg bench soak`, `fuzz`, `tracking-loss` and `install-size`; "
             "methodology in `docs/benchmarks.md`. The newest run of each kind is shown; "
             "`bench/results/reliability.json` keeps every run.", ""]
    for kind, (title, render) in RENDER.items():
        if data.get(kind):
            rec = data[kind][-1]
            lines += [*header(rec, f"{title}, run {rec['date']}"), *render(rec, rec["date"]), ""]
    return "\n".join(lines) + "\n"
