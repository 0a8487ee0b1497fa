"""A toy detector for test_distributed, and the script its torchrun runs.

The toy's loss is a mean over the scans of the batch of a loss of each scan
alone, with no BatchNorm and no random draws in the model: then N processes
with a batch of b each, their gradients averaged, compute the gradient of
one process with a batch of N x b exactly (up to rounding), and the trainer
must end both runs with the same parameters. PointRCNN and PV-RCNN are not
like this: their losses are normalised by the foreground points or RoIs of
the whole batch, their BatchNorm layers see only their own process's batch
(torch's SyncBatchNorm runs on CUDA only) and stage two samples RoIs from
each process's random stream.

    python -m torch.distributed.run --standalone --nproc_per_node 2 _distributed_worker.py \\
        DATASET OUT BATCH_PER_PROCESS [KILL_AT_FORWARD]

KILL_AT_FORWARD: rank 1 kills itself (SIGKILL) at that forward pass, as a
crash in the middle of an epoch.
"""

from __future__ import annotations

import copy
import os
import signal
import sys

import torch
from test_models import tiny_config
from torch import nn

from rote.models.detectors import Detector
from rote.training import train

TRAIN_SCANS = 8
EPOCHS = 2


class ToyNet(nn.Module):
    """Per point, the height from (x, y); the loss of a scan is its mean squared error."""

    checkpoint_format = "test.ToyNet/1"

    def __init__(self, config):
        super().__init__()
        self.config = copy.deepcopy(config)
        self.classes = list(config["model"]["classes"])
        width = config["model"]["toy_width"]
        self.net = nn.Sequential(nn.Linear(2, width), nn.Tanh(), nn.Linear(width, 1))
        self.forwards = 0
        self.kill_at = int(os.environ.get("TOY_KILL_AT_FORWARD", "0"))

    def forward(self, batch):
        self.forwards += 1
        if self.kill_at and self.forwards == self.kill_at and os.environ.get("RANK") == "1":
            os.kill(os.getpid(), signal.SIGKILL)
        pts = batch["points"]
        height = self.net(pts[..., :2] / 40.0).squeeze(-1)
        per_scan = ((height - pts[..., 2]) ** 2).mean(dim=1)
        loss = per_scan.mean()
        return {"loss": loss, "height": loss.detach(), "points": torch.tensor(float(pts.shape[1]))}

    def checkpoint(self):
        return {"config": copy.deepcopy(self.config), "model": self.state_dict(), "format": self.checkpoint_format}


TOY = Detector(
    "toy",
    ToyNet,
    lambda c: copy.deepcopy(c),
    ToyNet.checkpoint_format,
    ("loss", "height"),
    has_fbs=False,
    config_marker="toy_width",
)


def toy_config(batch_size: int) -> dict:
    cfg = tiny_config()  # PointRCNN's tiny data pipeline (ground-truth sampling and augmentation on)
    cfg["model"] = {"classes": ["Car", "Pedestrian", "Cyclist"], "toy_width": 16}
    cfg["data"]["augment"]["gt_sampling"]["per_class"] = {"Car": 6}
    cfg["train"].update(batch_size=batch_size, epochs=EPOCHS, log_every=1)
    return cfg


def train_toy(dataset, out, batch_size: int):
    from rote.data import KittiDataset

    ids = KittiDataset(dataset, "train").frame_ids[:TRAIN_SCANS]
    return train(toy_config(batch_size), dataset, out, detector=TOY, progress=False, frame_ids=ids, device="cpu")


if __name__ == "__main__":
    if len(sys.argv) not in (4, 5):
        sys.exit(__doc__)
    if len(sys.argv) == 5:
        os.environ["TOY_KILL_AT_FORWARD"] = sys.argv[4]
    train_toy(sys.argv[1], sys.argv[2], int(sys.argv[3]))
