"""Training and inference for the detectors of :mod:`rote.models`: samples
and augmentation (:mod:`rote.training.data`), the trainer
(:mod:`rote.training.trainer`) and prediction to OpenPCDet's result format
(:mod:`rote.training.predict`)."""

from .data import DetectionDataset, GTDatabase, augment, collate
from .predict import kitti_fields, predict
from .trainer import default_device, latest_checkpoint, read_log, train

__all__ = ["DetectionDataset", "GTDatabase", "augment", "collate", "default_device", "kitti_fields",
           "latest_checkpoint", "predict", "read_log", "train"]
