"""The bottom layer: what every other layer may use and that knows nothing of
LiDAR. Atomic file writes (:mod:`rote.utils.atomic`), the resumable batch
runner and its backends (:mod:`rote.utils.parallel`), argument checks
(:mod:`rote.utils.checks`), folder locks (:mod:`rote.utils.lockfile`), the
restricted unpickler and checkpoint loader (:mod:`rote.utils.safe_pickle`)
and the deprecated-path aliases (:mod:`rote.utils.deprecation`)."""
