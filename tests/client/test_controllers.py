"""The rule-based agents' decisions, with a fake face detector (boxes given by the test)."""

from __future__ import annotations

import numpy as np

from activeface.actions import Action
from activeface.client.controllers import Box, FaceBoxes, RuleController, fractions

FRAME = np.zeros((300, 400, 3), np.uint8)
# Boxes as fractions of the frame they were found in (a 400x300 one here).
CENTERED = fractions([(180, 120, 220, 170)], 400, 300)
RIGHT_OF_CENTER = fractions([(300, 120, 340, 170)], 400, 300)


def fake_detector(boxes: list[Box]) -> FaceBoxes:
    return lambda frame: boxes


def test_pixel_boxes_become_fractions_of_their_frame() -> None:
    assert fractions([(0, 0, 512, 384), (256, 192, 1024, 768)], 1024, 768) == [
        (0.0, 0.0, 0.5, 0.5), (0.25, 0.25, 1.0, 1.0)
    ]  # fmt: skip


def test_the_offset_is_the_same_whatever_camera_found_the_face() -> None:
    """A face right of centre in a 1024x768 recognition frame moves the drone as one right of
    centre in the 400x300 policy frame does: the boxes carry no pixel size."""
    hires = fractions([(760, 300, 860, 420)], 1024, 768)
    assert RuleController(fake_detector(hires), setup=2).decide(FRAME).action is Action.LEFT
    centred = fractions([(462, 300, 562, 420)], 1024, 768)
    assert RuleController(fake_detector(centred), setup=2).decide(FRAME).action is Action.STAY


def test_without_a_face_the_papers_rule_hovers_and_ours_searches() -> None:
    paper = RuleController(fake_detector([]), setup=2, search=False)
    decision = paper.decide(FRAME)
    assert decision.action is Action.STAY and not decision.recognize
    assert paper.name == "rule-paper"
    for setup, search_move in ((1, Action.FORWARD), (2, Action.RIGHT)):
        ours = RuleController(fake_detector([]), setup=setup)
        decision = ours.decide(FRAME)
        assert decision.action is search_move and decision.recognize


def test_both_center_the_face_then_recognize_and_walk_in_while_it_improves() -> None:
    for search in (True, False):
        rule = RuleController(fake_detector(RIGHT_OF_CENTER), setup=2, search=search)
        # A face right of centre is seen from the person's left: the drone moves left.
        assert rule.decide(FRAME).action is Action.LEFT
        rule = RuleController(fake_detector(CENTERED), setup=2, search=search)
        first = rule.decide(FRAME)
        assert first.action is Action.STAY and first.recognize
        rule.recognized(0.4)
        assert rule.decide(FRAME).action is Action.FORWARD
        assert rule.decide(FRAME).action is Action.STAY
        rule.recognized(0.3)  # worse than before: one step back, then hold there
        assert rule.decide(FRAME).action is Action.BACKWARD
        assert [rule.decide(FRAME).action for _ in range(3)] == [Action.STAY] * 3
