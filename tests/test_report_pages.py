"""respfit.report.markup, .sections and .html: the study report's sections are data, so
a new figure or table is one entry of SECTIONS; the page escapes what it shows."""

from __future__ import annotations

import pytest

from report_records import write_study
from respfit.report import markup, sections, write_study_report
from respfit.report.sections import Figure, Section


def test_markup_escapes_text_and_formats_numbers():
    assert markup.escape('<a href="x">&') == "&lt;a href=&quot;x&quot;&gt;&amp;"
    assert markup.num(1.23456) == "1.235" and markup.num(float("nan")) == "" and markup.num(None) == ""
    assert markup.p_value(0.0001234) == "1.23e-04" and markup.p_value(0.5) == "0.5000"
    page = markup.table(["a", "b"], [[("t", "<x>"), 2]], classes=["sig"])
    assert '<tr class="sig"><td class="t">&lt;x&gt;</td><td>2</td></tr>' in page
    assert markup.figures_html([("f.png", "a & b")]) == (
        '<figure><img src="f.png" alt="a &amp; b"><figcaption>a &amp; b</figcaption></figure>')


@pytest.fixture(scope="module")
def small_study(tmp_path_factory):
    identity = {"diaphragm": 8.0, "liver": 9.0}
    entries = [("P1", "exhale", m, seed, {"diaphragm": 2.0 + seed / 10 + i, "liver": 3.0 + i}, identity, 100)
               for i, m in enumerate(("adaptive-ea", "basic-ga")) for seed in range(3)]
    return write_study(tmp_path_factory.mktemp("pages") / "small", entries)


def test_a_new_section_is_one_entry_of_the_table(small_study, monkeypatch):
    """A section added to SECTIONS draws its figure into figures/ and appears on the page,
    in its place, with its table; nothing else changes."""
    from respfit.report.figures import _pyplot

    def histogram(ctx):
        plt = _pyplot()
        fig, ax = plt.subplots()
        ax.hist([r.evaluations for r in ctx.study.runs])
        yield Figure(("evaluations", "histogram"), fig, "evaluations per run <all>")

    new = Section("evaluations", "Evaluations per run", "How many evaluations each run used.",
                  figures=histogram, body=lambda ctx: markup.table(["runs"], [[len(ctx.study.runs)]]))
    monkeypatch.setattr(sections, "SECTIONS", sections.SECTIONS[:1] + (new,) + sections.SECTIONS[1:])
    page = write_study_report(small_study, maps=False).read_text(encoding="utf-8")
    assert (small_study / "figures" / "evaluations_histogram.png").is_file()
    assert 'src="figures/evaluations_histogram.png"' in page and "evaluations per run &lt;all&gt;" in page
    assert page.index("Final errors per patient and method") < page.index("Evaluations per run") \
        < page.index("Is the adaptive method more accurate")
    assert "<tr><td>6</td></tr>" in page  # its table: six runs


def test_optional_sections_without_content_are_left_out(small_study):
    page = write_study_report(small_study, maps=False).read_text(encoding="utf-8")
    assert "Mutation spread" not in page  # no run records a sigma
    assert "The model at the best parameters" not in page  # no link violations recorded
    assert "<h2>Error maps</h2>" in page and "No error maps drawn." in page  # not optional: says why it is empty
    titles = [s.title for s in sections.SECTIONS if s.title in page]
    assert titles == sorted(titles, key=page.index)  # in the table's order
