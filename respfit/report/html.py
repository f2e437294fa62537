"""report.html: one self-contained page (images referenced relative to it), laid out
from the report's sections (:data:`respfit.report.sections.SECTIONS`)."""

from __future__ import annotations

from .markup import STYLE, escape, figures_html, links_html
from . import sections
from .sections import ReportContext


def study_page(*, name: str, date: str, version: str, ctx: ReportContext, figures: dict) -> str:
    """The study report page: a header, the notes, then every section of
    :data:`~respfit.report.sections.SECTIONS` in order. figures : ``{section key:
    [(src, caption)]}``, the figures drawn for each section."""
    study = ctx.study
    parts = [f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
             f"<title>{escape(name)}: respfit study report</title><style>{STYLE}</style></head><body>",
             f"<h1>Study {escape(name)}</h1>",
             f"<p>Generated {escape(date)} by respfit {escape(version)}. {len(study.runs)} runs: "
             f"{len(study.patients)} patient(s) ({escape(', '.join(study.patients))}), methods "
             f"{escape(', '.join(study.methods))}; organs {escape(', '.join(ctx.organs))}. Adaptive method(s) "
             f"(optimiser class declares adaptive fitness): {escape(', '.join(ctx.adaptive) or 'none')}.</p>"]
    parts += [f'<p class="note">{escape(note)}</p>' for note in ctx.notes]
    for section in sections.SECTIONS:
        drawn = figures.get(section.key, [])  # figures drawn, or pages written (section.files)
        body = section.body(ctx) if section.body is not None else ""
        if section.optional and not drawn and not body:
            continue
        parts.append(f"<h{section.level}>{escape(section.title)}</h{section.level}>")
        parts.append(section.intro_html(ctx))
        if section.figures is not None:
            parts.append(figures_html(drawn) or (f"<p>{escape(section.empty)}</p>" if section.empty else ""))
        elif section.files is not None:
            parts.append(links_html(drawn) or (f"<p>{escape(section.empty)}</p>" if section.empty else ""))
        if body:
            parts.append(body)
    parts.append("</body></html>\n")
    return "\n".join(p for p in parts if p)
