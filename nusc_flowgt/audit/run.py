"""The audit of a finished build: every sample against the truth of the synthetic dataroot it was built
from (:func:`audit_build`), and the same build redone with other interpolators, side by side
(:func:`audit_interpolators`)."""
from __future__ import annotations

import dataclasses
import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

from nusc_flowgt.audit.accumulate import AuditAccumulator
from nusc_flowgt.audit.result import AuditResult
from nusc_flowgt.audit.truth import TRUTH_DIR, SceneTruth, sample_truth
from nusc_flowgt.errors import FlowGTError

#: ``progress(done, total, scene)``, called after each sample audited.
AuditProgress = Callable[[int, int, str], None]


def check_synthetic_dataroot(dataroot: Path | str) -> Path:
    """The dataroot, after checking it holds a truth sidecar (FlowGTError otherwise)."""
    root = Path(dataroot)
    if not (root / TRUTH_DIR / "manifest.json").is_file():
        raise FlowGTError(f"{root / TRUTH_DIR / 'manifest.json'} not found: `flowgt audit` scores the GT against "
                          "the synthetic world's truth, so --dataroot must be a dataset written by "
                          "`flowgt make-synthetic` (real nuScenes has no truth to audit against)")
    return root


def audit_build(build: Path | str, dataroot: Path | str, splits: Sequence[str] | None = None,
                progress: AuditProgress | None = None) -> AuditResult:
    """Audit every sample of a finished build against the truth of the dataroot it was built from.

    Args:
        build: the build folder (``flowgt build-infos --out``).
        dataroot: the synthetic dataroot (with ``synthetic_truth/``).
        splits: splits to audit (default: all of the build's).
        progress: ``progress(done, total, scene)`` after each sample.
    """
    from nusc_flowgt.io import BuildReader

    root = check_synthetic_dataroot(dataroot)
    acc = AuditAccumulator()
    with BuildReader(build) as reader:
        gt_cfg = dict(reader.config["gt"])
        gt_cfg["nsweeps"] = reader.nsweeps
        threshold = float(gt_cfg["dynamic_threshold"])
        todo = [t for sp in (splits or reader.splits) for t in reader.sample_tokens(sp)]
        truth: SceneTruth | None = None
        for i, tok in enumerate(todo):
            sample = reader.read(tok)
            if truth is None or truth.scene != sample.scene:
                truth = SceneTruth.load(root / TRUTH_DIR / f"{sample.scene}.npz")
            acc.add(sample, sample_truth(sample, reader.info(tok), truth, threshold, root))
            if progress is not None:
                progress(i + 1, len(todo), sample.scene)
    return acc.result(gt_cfg)


def audit_interpolators(build: Path | str, dataroot: Path | str, interps: Sequence[str],
                        splits: Sequence[str] | None = None, workers: int = 1, workdir: Path | str | None = None,
                        progress: AuditProgress | None = None) -> dict[str, AuditResult]:
    """Audit the build, and the same build redone with each other interpolator, side by side.

    For an interpolator other than the build's, the build is redone with only ``gt.interp``
    changed (same dataroot, version, splits, sweeps and every other option) in a temporary folder
    under ``workdir`` (default: the system's), audited, and removed.

    Returns:
        interpolator -> :class:`AuditResult`, in the order of ``interps``.
    """
    from nusc_flowgt.build import BuildConfig, build_infos
    from nusc_flowgt.gt import check_interp_options
    from nusc_flowgt.io import BuildReader

    root = check_synthetic_dataroot(dataroot)
    with BuildReader(build) as reader:
        manifest = dict(reader.manifest)
    config = BuildConfig.from_dict(manifest["config"])
    for name in interps:
        check_interp_options(name, config.gt.outside)
    results: dict[str, AuditResult] = {}
    for name in dict.fromkeys(interps):
        if name == config.gt.interp:
            results[name] = audit_build(build, root, splits, progress)
            continue
        tmp = Path(tempfile.mkdtemp(prefix=f"flowgt-audit-{name}-", dir=workdir))
        try:
            other = dataclasses.replace(config, gt=dataclasses.replace(config.gt, interp=name))
            build_infos(root, manifest["dataset"]["version"], tmp / "build", other, workers=workers,
                        skip_invalid=bool(manifest.get("skip_invalid", False)),
                        splits=list(splits or manifest["splits"]))
            results[name] = audit_build(tmp / "build", root, splits, progress)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return results
