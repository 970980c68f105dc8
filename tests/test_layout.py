"""The embed-core layout of runtime/ (docs/runtime.md, "What an app ships").

The flat modules of ``runtime/`` are what an app embeds next to ``PoseEstimator``; the
subpackages ``io/``, ``serve/`` and ``tools/`` are optional. So (1) importing and running the
estimator loads none of them (nor torch or smplx), (2) no embed-core module imports them, even
inside a function, and (3) a new flat module must be added to the documented list: a decision,
not an accident.
"""

from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
from bpg.bench.fixtures import device_poses, save_tiny_model

ROOT = Path(__file__).resolve().parents[1]
RUNTIME = ROOT / "runtime"
#: the embed core: runtime/*.py, as listed in docs/runtime.md, "What an app ships"
EMBED_CORE = {"__init__", "body", "conventions", "estimator", "features", "kinematics",
              "metadata", "posegraph", "reach", "resample", "rotations", "skeleton",
              # the estimator's stages (docs/runtime.md, "Stages")
              "device_input", "tracking", "ticks", "inference", "decoder", "frame_kernels",
              "pose_flags"}
OPTIONAL = ("io", "serve", "tools")


def test_estimator_loads_no_optional_subpackage(tmp_path):
    model = save_tiny_model(tmp_path / "tiny.onnx", window=8, fps=30.0)
    ts = np.arange(12) / 30.0
    h, l, r = device_poses(ts)
    code = textwrap.dedent(f"""
        import json, sys
        import numpy as np
        from bpg.runtime.estimator import PoseEstimator
        est = PoseEstimator({str(model)!r})
        est.fit_body(1.8)  # the lazily imported body fit
        h, l, r = (np.array(x) for x in {json.dumps([h.tolist(), l.tolist(), r.tolist()])})
        for i, t in enumerate({ts.tolist()!r}):
            est.step(t, h[i], l[i], r[i])
        print(json.dumps(sorted(sys.modules)))
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    loaded = json.loads(p.stdout.strip().splitlines()[-1])
    assert "bpg.runtime.estimator" in loaded
    optional = [m for m in loaded if m.split(".")[:3] in (["bpg", "runtime", s] for s in OPTIONAL)]
    assert optional == [], f"the embed core pulled in {optional}"
    heavy = [m for m in loaded if m.split(".")[0] in ("torch", "smplx")]
    assert heavy == [], f"the embed core pulled in {heavy}"


def _imported_modules(path: Path) -> set[str]:
    """Every module ``path`` (a module directly in bpg.runtime) imports, anywhere in it,
    as absolute names."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                base = node.module or ""
            else:
                pkg = ["bpg", "runtime"][: 2 - (node.level - 1)]
                base = ".".join(pkg + ([node.module] if node.module else []))
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
    return out


def test_embed_core_never_imports_optional_subpackages():
    bad = {}
    for path in sorted(RUNTIME.glob("*.py")):
        hits = sorted(m for m in _imported_modules(path)
                      if any(m == f"bpg.runtime.{s}" or m.startswith(f"bpg.runtime.{s}.")
                             for s in OPTIONAL))
        if hits:
            bad[path.name] = hits
    assert bad == {}, f"embed-core modules import io/serve/tools: {bad}"


def test_flat_runtime_is_the_documented_embed_core():
    flat = {p.stem for p in RUNTIME.glob("*.py")}
    assert flat == EMBED_CORE, (
        f"runtime/ flat modules {sorted(flat ^ EMBED_CORE)} differ from the embed core: a new "
        "module goes into io/, serve/ or tools/, or into EMBED_CORE and docs/runtime.md")
    dirs = {p.name for p in RUNTIME.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert dirs == {"assets", *OPTIONAL}
    for sub in OPTIONAL:
        assert (RUNTIME / sub / "__init__.py").is_file(), sub
    text = (ROOT / "docs" / "runtime.md").read_text()
    section = text.split("## What an app ships", 1)[1].split("\n## ", 1)[0]
    documented = set(re.findall(r"^\| `(\w+)\.py` \|", section, re.M))  # the table
    assert documented == EMBED_CORE, f"docs/runtime.md lists {sorted(documented ^ EMBED_CORE)}"
