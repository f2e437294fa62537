"""respfit's conformance suite on this plugin: one test case per check."""

from respfit.testing import parametrize_with_checks


@parametrize_with_checks(["cma", ("cma", {"restart_mode": "bipop", "boundary": "transform"})])
def test_conformance(optimizer, check):
    check(optimizer)
