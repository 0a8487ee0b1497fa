"""Training and inference for the detectors of :mod:`rote.models`: samples
and augmentation (:mod:`rote.training.data`), the trainer
(:mod:`rote.training.trainer`), prediction to OpenPCDet's result format
(:mod:`rote.training.predict`) and the torchrun processes of both
(:mod:`rote.training.distributed`)."""

from rote.training.data import DetectionDataset, GTDatabase, augment, collate
from rote.training.predict import kitti_fields, predict, predict_to_file
from rote.training.trainer import default_device, latest_checkpoint, read_log, train

__all__ = [
    "DetectionDataset",
    "GTDatabase",
    "augment",
    "collate",
    "default_device",
    "kitti_fields",
    "latest_checkpoint",
    "predict",
    "predict_to_file",
    "read_log",
    "train",
]
