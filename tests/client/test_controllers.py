"""The rule-based agents' decisions, with a fake face detector (boxes given by the test)."""

from __future__ import annotations

import numpy as np

from activeface.actions import Action
from activeface.client.controllers import RuleController

FRAME = np.zeros((300, 400, 3), np.uint8)
CENTERED = [(180, 120, 220, 170)]
RIGHT_OF_CENTER = [(300, 120, 340, 170)]


def fake_detector(boxes: list[tuple[int, int, int, int]]):  # type: ignore[no-untyped-def]
    return lambda frame: boxes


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
