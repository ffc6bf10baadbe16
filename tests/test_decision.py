import pytest

from activeface.decision import DEFAULT_CUTOFF_DISTANCE, confidence


def test_confidence_is_one_minus_d_over_a_below_cutoff() -> None:
    assert confidence(0.15, 0.6) == pytest.approx(0.75)
    assert confidence(0.0, 0.6) == 1.0


def test_confidence_is_zero_at_and_past_cutoff() -> None:
    assert confidence(0.6, 0.6) == 0.0
    assert confidence(0.9, 0.6) == 0.0


def test_default_cutoff_is_dlibs_operating_point() -> None:
    assert DEFAULT_CUTOFF_DISTANCE == 0.6


@pytest.mark.parametrize(("distance", "cutoff"), [(-0.1, 0.6), (0.1, 0.0), (0.1, -1.0)])
def test_confidence_rejects_invalid_arguments(distance: float, cutoff: float) -> None:
    with pytest.raises(ValueError):
        confidence(distance, cutoff)
