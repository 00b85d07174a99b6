"""The one path of a calibration: record batches of a log, from a file or from memory, fed
to the Smoother as they come, which puts the IMU streams on the reference clock
(memscal.io.timing: stamps regularized, the MEMS clock offset applied) and solves chunk by
chunk. ``memscal calibrate``, the service worker, ``compare`` and ``pipeline`` all come
here.

Public names: calibrate, calibrate_file.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import replace

import numpy as np

from memscal.coefficients import CoefficientSet
from memscal.gnss_reference import gnss_config, reference_kind, with_gnss_reference
from memscal.graph import factors as fx
from memscal.graph.coarse import coarse_biases, coarse_mounting, needs_coarse
from memscal.graph.config import SmootherConfig
from memscal.graph.smoother import Smoother
from memscal.io.records import CalibrationLog, LogMetadata
from memscal.noise.auto import MAX_SCAN_S, fill_missing_noise, identify_noise, needs_noise
from memscal.resources import bound_heap

#: MEMS batches between two solver steps (a batch of the log writer is ~5 s at 200 Hz).
STEP_EVERY_BATCHES = 20


def _run(meta: LogMetadata, batches: Iterable[tuple[str, object]], cfg: SmootherConfig,
         factory: CoefficientSet | None, progress, expected_end_s: float | None,
         counts: dict[str, int] | None = None, noise: dict | None = None, head=None):
    """Feed ("mems" | "reference" | "reference_imu", record) batches to a Smoother;
    ("step", None) eliminates the complete chunks. ``noise``: identified from the log
    (memscal.noise.auto), filling what the prior lacks; ``head()``: the log's first MEMS
    samples and reference solution (the coarse stage of a broad prior, memscal.graph.
    coarse)."""
    bound_heap()          # freed blocks return to the kernel (memscal.resources)
    factory, meta, noise_report = fill_missing_noise(factory, meta, noise)
    mount = None
    vehicle = meta.extra.get("gnss_alignment", {}).get("vehicle_mounting")
    if "mounting" in (cfg.estimate_groups or ()) and meta.extra.get("reference_kind") == "gnss":
        # against GNSS the stand-in attitude is the MEMS's own: only the course over ground
        # (memscal.vehicle, already declared in meta) says where the vehicle points
        mount = {"declared_rpy_rad": np.asarray(meta.mounting_rpy_rad if vehicle is None
                                                else vehicle["declared_rpy_rad"], float),
                 "coarse": None if vehicle is None else {
                     "rpy_rad": np.asarray(vehicle["rpy_rad"]), "intervals": vehicle["epochs"],
                     "spread": None, "residual_fraction": None,
                     "scatter_deg": vehicle["scatter_deg"]}}
    elif "mounting" in (cfg.estimate_groups or ()):
        # the large rotation first, from the motion: the smoother linearizes about it
        mount = {"declared_rpy_rad": np.asarray(meta.mounting_rpy_rad, float),
                 "coarse": None if head is None else coarse_mounting(*head(), meta)}
        if mount["coarse"] is not None:
            meta = replace(meta, mounting_rpy_rad=mount["coarse"]["rpy_rad"])
    cal = Smoother(meta, cfg, factory, progress, expected_end_s=expected_end_s)
    cal.noise_report = noise_report
    cal.mounting_stage = mount
    if head is not None and needs_coarse(cal.prior.sigma[fx.SL_BG]):
        cal.start_from_coarse(coarse_biases(*head(), meta))
    if counts:
        cal.reserve(counts.get("mems", 0), counts.get("reference", 0),
                    counts.get("reference_imu", 0))
    for kind, rec in batches:
        if kind == "step":
            cal.step()
        elif kind == "mems":
            cal.add(mems=rec)
        elif kind == "reference":
            cal.add(reference=rec)
        elif kind == "reference_imu" and cfg.use_increments:
            cal.add(reference_imu=rec)
    return cal.finish()


def calibrate(log: CalibrationLog, config: SmootherConfig | None = None,
              factory: CoefficientSet | None = None, progress=None):
    """Calibrate a log held in memory: its streams are fed in time slices of one chunk,
    as a file's batches would be. A log with GNSS fixes and no reference attitude is
    calibrated against the GNSS (memscal.gnss_reference)."""
    cfg = config or SmootherConfig()
    if reference_kind(log) != "ins":
        log = with_gnss_reference(log, cfg.estimate_time_offset, cfg.vehicle)
        cfg = gnss_config(cfg, log)
    step_s = cfg.chunk_keyframes * cfg.keyframe_dt_s
    streams = {"mems": log.mems, "reference": log.reference,
               "reference_imu": log.reference_imu}

    def batches():
        present = {k: r for k, r in streams.items() if r is not None and len(r)}
        t0 = min(r.time_s[0] for r in present.values())
        t1 = max(r.time_s[-1] for r in present.values())
        # one array of edges: consecutive slices share each edge exactly
        edges = t0 + step_s * np.arange(int(np.ceil((t1 - t0) / step_s)) + 2)
        cuts = {k: np.searchsorted(r.time_s, edges, side="left") for k, r in present.items()}
        for i in range(edges.size - 1):
            for kind, rec in present.items():
                a, b = cuts[kind][i], cuts[kind][i + 1]
                if b > a:
                    yield kind, _slice(rec, a, b)
            yield "step", None

    end = float(min(log.mems.time_s[-1], log.reference.time_s[-1]))
    noise = None
    if cfg.identify_noise and needs_noise(factory, log.metadata):
        noise = identify_noise(log.mems, log.reference, log.metadata.mems_rate_hz)
    counts = {k: len(r) for k, r in streams.items() if r is not None}
    return _run(log.metadata, batches(), cfg, factory, progress, end, counts, noise,
                lambda: (log.mems, log.reference))


def calibrate_file(path: str | os.PathLike, config: SmootherConfig | None = None,
                   factory: CoefficientSet | None = None, noise=None, progress=None):
    """Calibrate a log file, streaming it (memory holds the smoother's inputs, not the
    file). ``noise``: a noise model (memscal.noise.model.load_noise) whose densities and
    drift models replace the prior's."""
    from memscal.io import schemas as S
    from memscal.io.reader import LogReader

    cfg = config or SmootherConfig()
    reader = LogReader(path)
    chans = {c.topic: c for c in reader.channels()}
    meta = reader.metadata
    if noise is not None:
        from memscal.noise.model import with_noise_prior

        factory, meta = with_noise_prior(factory, meta, noise)
    if S.TOPIC_GNSS in chans and not _reference_has_attitude(reader, chans):
        # against the GNSS alone: the alignment needs the whole drive, held in memory
        log = replace(reader.read(), metadata=meta)
        return calibrate(log, cfg, factory, progress)
    kinds = {S.TOPIC_MEMS: "mems", S.TOPIC_REFERENCE: "reference",
             S.TOPIC_REFERENCE_IMU: "reference_imu"}
    topics = [t for t in kinds if t in chans and (t != S.TOPIC_REFERENCE_IMU
                                                  or cfg.use_increments)]
    counts = {kinds[t]: (chans[t].samples or 0) for t in topics}
    mems_ch = chans.get(S.TOPIC_MEMS)
    end = mems_ch.last_time_s if mems_ch is not None else None
    identified = None
    got: list = []

    def head():
        if not got:
            got.append(_head(reader, mems_ch.first_time_s + MAX_SCAN_S))
        return got[0]

    if cfg.identify_noise and needs_noise(factory, meta) and mems_ch is not None:
        identified = identify_noise(*head(), meta.mems_rate_hz, str(path))

    def batches():
        n = 0
        for topic, rec in reader.iter_batches(topics):
            yield kinds[topic], rec
            n += topic == S.TOPIC_MEMS
            if n % STEP_EVERY_BATCHES == 0 and topic == S.TOPIC_MEMS:
                yield "step", None

    return _run(meta, batches(), cfg, factory, progress, end, counts, identified,
                head if mems_ch is not None else None)


def _reference_has_attitude(reader, chans) -> bool:
    """Whether the file's reference solution has an attitude (its first batch's)."""
    from memscal.io import schemas as S

    if S.TOPIC_REFERENCE not in chans:
        return False
    for _, rec in reader.iter_batches([S.TOPIC_REFERENCE]):
        return bool(np.all(np.isfinite(rec.quat_bn)))
    return False


def _head(reader, end_s: float):
    """The MEMS samples and reference solution of a file up to end_s (the static search)."""
    from memscal.io import schemas as S
    from memscal.io.records import ImuSamples, ReferenceNav

    mems, ref = [], []
    for topic, rec in reader.iter_batches([S.TOPIC_MEMS, S.TOPIC_REFERENCE], end_s=end_s):
        (mems if topic == S.TOPIC_MEMS else ref).append(rec)
    empty = ImuSamples(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))
    return ImuSamples.concat(mems) or empty, ReferenceNav.concat(ref)


def _slice(rec, a: int, b: int):
    if hasattr(rec, "slice"):
        return rec.slice(a, b)
    return type(rec)(**{k: (None if v is None else v[a:b]) for k, v in rec.__dict__.items()})
