"""Run by test_train under torchrun: train a few steps and save this rank's weights."""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

import torch

from pih.checkpoint import TrainConfig, variant_config
from pih.train import train

if __name__ == "__main__":
    cache, out = Path(sys.argv[1]), Path(sys.argv[2])
    model = dataclasses.replace(variant_config("full"), num_free_move=4)
    cfg = TrainConfig(
        variant="full", model=model, steps=3, batch_size=2, lr=1e-3, seed=0, val_every=100, checkpoint_every=100
    )
    result = train(cfg, cache, out, progress=False, threads=1)
    rank = int(os.environ["RANK"])
    torch.save(result.model.state_dict(), out / f"rank{rank}.pt")
