"""Write ``tests/golden/train_v1/``: a checkpoint of a tiny run killed after step 6 (its
``last.pt`` is the one of step 4) and the weights the uninterrupted run ends with.

``tests/test_train.py::test_checkpoint_from_before_the_split_resumes_exactly`` resumes the
first with today's code and compares with the second, so a change to the checkpoint contents,
the recipe checks or the RNG streams that breaks a running sweep's ``--resume`` fails a test.
The committed files were written with models/train.py of commit 51cb7d9, before the split
into models/checkpoint.py (``git show 51cb7d9:models/train.py > models/train.py``, run, restore);
rerun only on purpose (``python tests/make_train_golden.py``), never to make a test pass.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
OUT = HERE / "golden" / "train_v1"
sys.path.insert(0, str(HERE))

#: The run, with paths relative to the working directory so that the recipe check on
#: ``--resume`` (split names compared as given) passes wherever the test runs.
OPTIONS = dict(config="tiny", data="cache", out="run", samples=16 * 12, batch=16, lr=1e-3,
               threads=1, ckpt_every=4, val_every=5, val_samples=64, log_every=2,
               train_split="cache/train.txt", val_split="cache/val.txt", progress=False)


def main() -> int:
    from _train_synth import tiny_factory, tiny_loss, write_cache
    from bpg.models import train as T
    from bpg.models.checkpoint import load_checkpoint_dict

    torch.set_num_threads(1)
    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)
        write_cache(Path("cache"))
        T.train(T.TrainOptions(**{**OPTIONS, "out": "full"}), tiny_factory, tiny_loss)
        full = load_checkpoint_dict("full/last.pt")
        T.train(T.TrainOptions(**OPTIONS, stop_after=6), tiny_factory, tiny_loss)
        (OUT / "last_step4.pt").write_bytes(Path("run/last.pt").read_bytes())
        torch.save({"step": full["step"], "model_state": full["model_state"],
                    "sampler": full["sampler"], "best_val_mpjpe": full["best_val_mpjpe"],
                    "log_steps": [int(r.split(",")[0]) for r in
                                  Path("full/log.csv").read_text().splitlines()[1:]]},
                   OUT / "final_step12.pt")
    return 0


if __name__ == "__main__":
    sys.exit(main())
