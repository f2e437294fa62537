"""respfit.organs: one table of organs, read by every layer in its one order."""

from __future__ import annotations

import pytest

from respfit import organs


def test_the_table_names_each_organ_once_with_a_known_role():
    assert len(set(organs.NAMES)) == len(organs.NAMES)
    assert {o.role for o in organs.ORGANS} <= set(organs.ROLES)
    assert organs.DEFORMED == ("diaphragm", "liver")  # the source fitness's term order
    assert organs.MESHED == ("diaphragm", "liver", "ribs")
    assert organs.REFERENCE_ONLY == ("ribs",) and organs.HELPERS == ("lung_bases", "abdomen")
    assert organs.ALPHA_ORGAN == organs.DRIVEN == "diaphragm"
    assert organs.followers("diaphragm") == ("liver",) and organs.organ("diaphragm").anchor == "ribs"


def test_an_unknown_organ_names_the_known_ones():
    with pytest.raises(KeyError, match="unknown organ 'spleen'; known organs: diaphragm, liver, ribs"):
        organs.organ("spleen")


def test_label_maps_prepare_the_model_and_the_parameters_read_the_table():
    from respfit import labelmaps
    from respfit.model import parameters, respiration
    from respfit.prepare import REFERENCE_ONLY_ORGANS, TETRAHEDRA_PRESETS, TETRAHEDRAL_ORGANS

    assert labelmaps.MESHED_ORGANS == organs.MESHED and labelmaps.KNOWN_ORGANS == organs.NAMES
    assert labelmaps.RESPFIT_LABELS == {o.name: o.respfit_labels for o in organs.ORGANS if o.respfit_labels}
    assert "diaphragm" not in labelmaps.TOTALSEGMENTATOR_LABELS  # TotalSegmentator has no diaphragm class
    assert TETRAHEDRAL_ORGANS == organs.TETRAHEDRAL and REFERENCE_ONLY_ORGANS == organs.REFERENCE_ONLY
    for preset in TETRAHEDRA_PRESETS.values():
        assert tuple(preset["tet_edge_mm"]) == organs.TETRAHEDRAL
    assert TETRAHEDRA_PRESETS["ftetwild"]["tet_epsilon"] == {o: organs.organ(o).ftetwild_epsilon
                                                            for o in organs.TETRAHEDRAL}
    assert respiration.ORGANS == organs.DEFORMED
    assert (respiration.DRIVEN, respiration.FOLLOWER, respiration.ANCHOR) == ("diaphragm", "liver", "ribs")
    for organ in organs.DEFORMED:
        assert all(name in parameters.INDEX for name in parameters.limit_names(organ))


def test_messages_say_organ_names_in_words():
    assert organs.in_words(("lung_bases",)) == "lung bases"
    assert organs.in_words(("liver", "abdomen")) == "liver/abdomen"
