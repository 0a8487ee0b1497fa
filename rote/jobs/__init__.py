"""Dataset-level jobs (resumable, parallel batch work over the scans of a dataset)."""

from .ppscore import JobResult, format_report, reference_frames, run_ppscore_job, score_report

__all__ = ["JobResult", "format_report", "reference_frames", "run_ppscore_job", "score_report"]
