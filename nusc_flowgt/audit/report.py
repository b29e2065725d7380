"""The audit's report files: ``audit.json`` and ``audit.md``, one section per interpolator, and the
comparison of interpolators side by side."""
from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from nusc_flowgt.audit.result import AuditResult, fmt_error, fmt_number


def comparison_markdown(results: Mapping[str, AuditResult]) -> str:
    """Interpolators side by side: mean / p95 error of moving objects by motion type, and shares."""
    cols = ["moving objects", "moving, interpolated boxes", "moving, extrapolated / held boxes",
            "constant_velocity", "accelerating", "turning", "static"]
    head = "| interp | " + " | ".join(f"{c}: mean / p95 (m)" for c in cols) + " | true inst. % | true seg. % |"
    out = [head, "|---" + "|---:" * (len(cols) + 2) + "|"]
    for name, r in results.items():
        s = r.summary()
        obj = s["objects (10 classes)"]
        row = " | ".join(f"{fmt_error(s[c].mean_error)} / {fmt_error(s[c].p95_error)}" for c in cols)
        out.append(f"| {name} | {row} | {fmt_number(obj.instance_ok, '.2f')} | {fmt_number(obj.segment_ok, '.2f')} |")
    return "\n".join(out) + "\n"


def write_audit(results: Mapping[str, AuditResult], out_dir: Path | str) -> tuple[Path, Path]:
    """Write ``audit.json`` and ``audit.md`` (one section per interpolator, plus the comparison)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = {name: r.to_dict() for name, r in results.items()}
    jpath, mpath = out / "audit.json", out / "audit.md"
    jpath.write_text(json.dumps(doc, indent=1), encoding="utf-8")
    parts = ["## GT audit against the synthetic truth", ""]
    if len(results) > 1:
        parts += ["### Interpolators side by side", "", comparison_markdown(results)]
    for name, r in results.items():
        parts.append(r.to_markdown(f"interp {name}"))
    mpath.write_text("\n".join(parts), encoding="utf-8")
    return jpath, mpath
