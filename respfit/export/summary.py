"""Readable text of an export summary (``export.json``), for ``respfit export`` and
``respfit show``."""

from __future__ import annotations


def _num(v, fmt: str = ".3f") -> str:
    return "-" if v is None else format(v, fmt)


def _size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


def overlap_lines(summary: dict) -> list[str]:
    """Dice and HD95 per state and organ: no motion, warped, warped inside the model."""
    lines = [f"  {'state':<10} {'organ':<10} {'Dice no motion':>14} {'warped':>7} {'in model':>8}"
             f"   {'HD95 mm no motion':>17} {'warped':>7} {'in model':>8}"]
    for state, entry in summary["states"].items():
        overlap = entry.get("overlap")
        if overlap is None:
            continue
        if "skipped" in overlap:
            lines.append(f"  {state:<10} skipped: {overlap['skipped']}")
            continue
        for organ, o in overlap.items():
            n, w, m = o["no_motion"], o["warped"], o["warped_in_model"]
            lines.append(f"  {state:<10} {organ:<10} {_num(n['dice']):>14} {_num(w['dice']):>7} {_num(m['dice']):>8}"
                         f"   {_num(n['hd95_mm'], '.2f'):>17} {_num(w['hd95_mm'], '.2f'):>7} {_num(m['hd95_mm'], '.2f'):>8}")
    return lines


def summary_text(summary: dict) -> str:
    """A multi-line summary of an export."""
    g = summary["grid"]
    lines = [f"export of {summary['result']}",
             f"grid {'x'.join(map(str, g['size']))} voxels at {'x'.join(f'{s:g}' for s in g['spacing'])} mm "
             f"(world LPS mm); band {summary['band_mm']:.2f} mm; outside the model: "
             + ("zero" if summary["extension"] == "none" else f"smooth, sigma {summary['extension_sigma_mm']:g} mm"),
             "", "per state: backward field's inversion error |v + u(q + v)| inside the deformed tetrahedra; "
                 "forward field at the reference surfaces vs the simulated surfaces (RMS / 95% / max)"]
    for state, e in summary["states"].items():
        inv = e["inversion_error"]
        check = ", ".join(f"{o} {_num(c['rms_mm'])} / {_num(c['p95_mm'])} / {_num(c['max_mm'])} mm"
                          for o, c in e["surface_check"].items())
        sizes = ", ".join(f"{k} {_size(v['bytes'])}" for k, v in e.get("files", {}).items())
        lines.append(f"  {state}: inversion mean {_num(inv['mean_mm'])} / 95% {_num(inv['p95_mm'])} / max "
                     f"{_num(inv['max_mm'])} mm; surfaces {check}; {e['time_s']:.1f} s")
        if sizes:
            lines.append(f"    {sizes}")
    if any("overlap" in e for e in summary["states"].values()):
        lines += ["", "reference labels warped into each state (SimpleITK Resample through the backward field):"]
        lines += overlap_lines(summary)
    lines += ["", f"breathing.glb {_size(summary['glb']['bytes'])}, breathing.pvd and pieces {_size(summary['pvd']['bytes'])}; "
                  f"{_size(summary['total_bytes'])} in all; {summary['time_s']:.1f} s, peak memory "
                  f"{summary['peak_memory_gib']:.2f} GiB"]
    return "\n".join(lines)


def find_summary(result_path) -> tuple[dict | None, str]:
    """The export summary of the fit ``result_path`` at its default place
    (``<FIT>-export/export.json`` beside it) if it is this result's (same sha256), and a
    note saying where it was found, or how to make it."""
    import json
    from pathlib import Path

    from ..patient import file_sha256

    result_path = Path(result_path)
    folder = result_path.with_name(result_path.stem + "-export")
    path = folder / "export.json"
    how = f"run 'respfit export {result_path}' (it writes {folder}/), then 'respfit show' again"
    if not path.is_file():
        return None, f"Dice and HD95 of the warped labels: not computed yet; {how}"
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None, f"Dice and HD95: {path} cannot be read; {how}"
    if summary.get("result_sha256") != file_sha256(result_path):
        return None, f"Dice and HD95: {path} is of another version of {result_path.name}; {how}"
    return summary, f"Dice and HD95 from {path}"
