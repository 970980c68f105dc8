"""Results files, one way for every benchmark: ``<name>.json`` keeps every run, ``<name>.md`` is
rendered from it under one run header; derived reports are rewritten whole."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bpg.runtime.io.atomic import atomic_write_text

from .env import load_average


def default_results() -> Path | None:
    """``bench/results`` of the source checkout this module lives in, wherever the command runs
    from; None when installed (site-packages has no results folder to write into)."""
    here = Path(__file__).resolve().parent
    return here / "results" if (here.parent / "pyproject.toml").is_file() else None


def comma_list(item: Callable[[str], Any] = str) -> Callable[[str], list]:
    """An argparse type: a comma list of ``item`` values, blanks dropped ("" is none)."""

    def parse(text: str) -> list:
        return [item(x.strip()) for x in text.split(",") if x.strip()]

    parse.__name__ = f"comma list of {getattr(item, '__name__', 'values')}"
    return parse


#: The options several benchmarks share: one spelling and one help text each.
OPTIONS: dict[str, dict[str, Any]] = {
    "out": {"type": Path, "default": None,
            "help": "results folder (default: the source checkout's bench/results)"},
    "model": {"default": None, "help": "ONNX model (default: the shipped one, else the tiny "
              "test model)"},
    "cache": {"default": None, "help": "motion cache (default: ./cache)"},
    "cores": {"default": "0", "type": comma_list(int),
              "help": "comma list of cores to pin to ('': no pinning)"},
    "note": {"default": "", "help": "a paragraph for the results"},
}


def add_options(parser, *names: str, **changed: dict[str, Any]) -> None:
    """Add the shared options ``names`` and ``changed`` (``--out`` always); ``changed[name]``
    overrides some of that option's settings."""
    for name in dict.fromkeys((*names, *changed, "out")):
        parser.add_argument(f"--{name}", **{**OPTIONS[name], **changed.get(name, {})})


def out_path(out: Path | None, name: str = "") -> Path:
    """The ``--out`` given, else its default; a clear exit when there is no checkout."""
    if out is not None:
        return Path(out)
    base = default_results()
    if base is None:
        raise SystemExit("bpg bench: not run from a source checkout; pass --out DIR")
    return base / name if name else base


def append_run(path: Path, key: str, record: dict[str, Any]) -> dict[str, Any]:
    """Add ``record`` to the list ``key`` of the JSON file ``path`` (created if absent, an
    unreadable one started afresh), written atomically; returns the whole file's data. A file
    written before runs were appended (one run, no ``runs`` list) keeps that run as the first."""
    path.parent.mkdir(parents=True, exist_ok=True)
    data: dict[str, Any] = {}
    if path.is_file():
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            data = {}
    if key == "runs" and data and "runs" not in data:
        data = {"runs": [data]}
    data.setdefault(key, []).append(record)
    atomic_write_text(path, json.dumps(data, indent=1, default=float) + "\n")
    return data


def write_run(out: Path, name: str, record: dict[str, Any],
              render: Callable[[dict[str, Any]], str], key: str = "runs") -> tuple[Path, Path]:
    """Close ``record`` (the load average after the run, unless it has one), append it to
    ``out/name.json`` and re-render ``out/name.md`` from all of it."""
    record.setdefault("loadavg_after", load_average())
    js, md = out / f"{name}.json", out / f"{name}.md"
    atomic_write_text(md, render(append_run(js, key, record)))
    return md, js


def write_report(stem: Path, markdown: str, data: dict[str, Any]) -> tuple[Path, Path]:
    """A derived report: ``stem.md`` and ``stem.json`` rewritten whole, atomically."""
    md, js = stem.with_name(stem.name + ".md"), stem.with_name(stem.name + ".json")
    atomic_write_text(md, markdown)
    atomic_write_text(js, json.dumps(data, indent=1, default=float) + "\n")
    return md, js


def table(head: list[str], rows, align: str = "") -> list[str]:
    """A Markdown table: the header, its rule (``align``: one letter per column, ``r`` for
    right-aligned, anything else left; default all left) and one line per row of cells."""
    rule = "|" + "".join("---:|" if a == "r" else "---|" for a in align.ljust(len(head), "l"))
    return ["| " + " | ".join(head) + " |", rule,
            *("| " + " | ".join(str(c) for c in row) + " |" for row in rows)]


def fmt(x: Any, nd: int = 1) -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def header(rec: dict[str, Any], title: str) -> list[str]:
    """The Markdown lines that open every run: what ran, where, when, on what load (and, for a
    run of one model file, what that file says it was trained on)."""
    meta, cpu = rec.get("model_meta") or {}, rec["cpu"]
    model = ([f"- model metadata: config {meta.get('config', '?')}, "
              f"{meta.get('precision', '?')}, trained on: {meta.get('training_data') or '?'}"]
             if meta else [])
    return [
        f"### {title}",
        "",
        f"- command: `{rec['command']}`",
        f"- date (UTC): {rec['date']}; git {rec['git']}",
        f"- machine: {cpu['model']}, {cpu['logical_cores']} logical cores, flags "
        f"{' '.join(cpu['key_flags'])}; cache {cpu.get('cache', '')}; "
        f"kernel {cpu.get('kernel', '')}",
        f"- versions: {', '.join(f'{k} {v}' for k, v in rec['versions'].items())}",
        f"- load average before: {rec.get('loadavg_before')}, after: "
        f"{rec.get('loadavg_after')}; busy processes before: "
        f"{', '.join(rec.get('busy_processes_before') or []) or 'none'}",
        *_load_warning(rec),
        *model,
        "",
    ]


def _load_warning(rec: dict[str, Any]) -> list[str]:
    """A bold line when the machine was busy: the figures are then upper bounds."""
    cores = rec["cpu"].get("logical_cores") or 1
    loads = [x for x in (rec.get("loadavg_before") or [])[:1] + (
        rec.get("loadavg_after") or [])[:1] if x is not None]
    if loads and max(loads) > 0.5 * cores:
        return [f"- **loaded machine** (1-min load average up to {max(loads):.1f} on {cores} "
                "logical cores, from other jobs): wall-time figures are upper bounds; the "
                "thread-CPU columns are closer to the cost of a frame (still inflated by "
                "SMT/cache contention). Rerun on a quiet machine for final figures."]
    return []
