"""Edge controllers: frame in, action out. The learned policy and the paper's two baselines.

- :class:`PolicyController`: the exported ONNX policy (the paper's agent), greedy.
- :class:`RuleController`: the rule-based agents. A face detector runs at every pose (the
  recognition service's ``/v1/detect``, or one in-process), by default on the drone's
  recognition camera, as a deployed rule agent would use its best camera (``rule_camera``);
  with a face off-centre it arcs to centre it; otherwise it alternates recognising (*stay*) and
  moving forward while the confidence rises, steps back once when it falls, and then holds
  (stays) at the maximum.
  Without a face, ``search=True`` (``rule_search``, ours) searches (setup 2: arc moves; setup 1:
  forward); ``search=False`` (``rule_paper``, the paper's) hovers without recognising.
- :class:`StaticController`: always *stay*.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from activeface.actions import Action, actions_for
from activeface.frames import RESIZE_METHODS, ResizeMethod, resize_frame
from activeface.model_card import PolicyCardError, check_card_metadata, load_verified_card


@dataclass(frozen=True)
class Decision:
    action: Action
    probs: list[float] = field(default_factory=list)
    policy_ms: float = 0.0
    recognize: bool = True
    """False: a *stay* that only hovers, without calling the recognizer."""


class Controller(Protocol):
    name: str
    setup: int

    def decide(self, frame: NDArray[np.uint8]) -> Decision:
        """The action for ``frame`` (H, W, 3) uint8, any size."""
        ...

    def recognized(self, confidence: float) -> None:
        """Feedback after a *stay*: the confidence reached (0 when not recognised)."""
        ...

    def reset(self) -> None:
        """A new mission starts."""
        ...

    def memory(self) -> object:
        """What the controller carries from one frame to the next, hashable: the same memory
        and the same frame give the same decision (() for a controller without memory)."""
        ...


class OnnxPolicy:
    """An exported policy (``.onnx`` + model card ``.json`` beside it) run by ONNX Runtime.

    Refused with :class:`activeface.model_card.PolicyCardError` (a ``ValueError``) when the file
    is not the one its card lists or the card was changed after export."""

    def __init__(self, path: Path, threads: int = 1, providers: list[str] | None = None) -> None:
        import onnxruntime

        path = Path(path)
        self.card: dict[str, Any] = load_verified_card(path)
        height_px, width_px, _ = self.card["input"]["shape"]
        self.input_size = (int(width_px), int(height_px))
        resize = self.card["input"].get("resize")
        if resize not in RESIZE_METHODS:
            raise PolicyCardError(
                f"{path}: its card's input.resize {resize!r} is none of "
                f"{', '.join(RESIZE_METHODS)}; re-export it with this version"
            )
        self.input_resize: ResizeMethod = resize
        self.setup = int(self.card["setup"])
        self.actions = actions_for(self.setup)
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self._session = onnxruntime.InferenceSession(
            str(path), options, providers=providers or ["CPUExecutionProvider"]
        )
        check_card_metadata(path, self.card, self._session.get_modelmeta().custom_metadata_map)

    def probs(self, frame: NDArray[np.uint8]) -> NDArray[np.float32]:
        """Action probabilities (n_actions,) for a frame of any size."""
        resized = resize_frame(frame, *self.input_size, self.input_resize)
        output: NDArray[np.float32] = self._session.run(["probs"], {"frame": resized})[0][0]
        return output


class PolicyController:
    name = "policy"

    def __init__(self, policy: OnnxPolicy) -> None:
        self.policy = policy
        self.setup = policy.setup

    def decide(self, frame: NDArray[np.uint8]) -> Decision:
        start = time.perf_counter()
        probs = self.policy.probs(frame)
        policy_ms = (time.perf_counter() - start) * 1000
        action = self.policy.actions[int(np.argmax(probs))]
        return Decision(action, [round(float(p), 6) for p in probs], policy_ms)

    def recognized(self, confidence: float) -> None:
        pass

    def reset(self) -> None:
        pass

    def memory(self) -> object:
        return ()


class StaticController:
    name = "static"

    def __init__(self, setup: int = 2) -> None:
        self.setup = setup

    def decide(self, frame: NDArray[np.uint8]) -> Decision:
        return Decision(Action.STAY)

    def recognized(self, confidence: float) -> None:
        pass

    def reset(self) -> None:
        pass

    def memory(self) -> object:
        return ()


Box = tuple[float, float, float, float]
"""A face box (x1, y1, x2, y2) as fractions of the width and height of the frame it was found in."""

FaceBoxes = Callable[[NDArray[np.uint8]], list[Box]]
"""The faces at the pose of a policy frame, largest first: found in that frame, or in the drone's
recognition camera at the same pose (the frame is then only the moment)."""


def fractions(
    boxes_px: list[tuple[int, int, int, int]], width_px: int, height_px: int
) -> list[Box]:
    """Pixel boxes of a ``width_px`` x ``height_px`` frame as :data:`Box` fractions."""
    return [(x1 / width_px, y1 / height_px, x2 / width_px, y2 / height_px)
            for x1, y1, x2, y2 in boxes_px]  # fmt: skip


class RuleController:
    """A rule-based agent (see the module docstring)."""

    #: A face whose centre is more than this fraction of the width off-centre is re-centred.
    CENTER_TOLERANCE = 0.04

    def __init__(self, detect: FaceBoxes, setup: int = 2, search: bool = True) -> None:
        self.setup = setup
        self.search = search
        self.name = "rule" if search else "rule-paper"
        self._detect = detect
        self.reset()

    def reset(self) -> None:
        self._best = -1.0
        self._holding = False
        self._step_back = False
        self._recognize_next = True

    def memory(self) -> object:
        return (self._best, self._holding, self._step_back, self._recognize_next)

    def decide(self, frame: NDArray[np.uint8]) -> Decision:
        start = time.perf_counter()
        action = self._choose(frame)
        hover = action is None
        return Decision(
            Action.STAY if action is None else action,
            [],
            (time.perf_counter() - start) * 1000,
            recognize=not hover,
        )

    def _choose(self, frame: NDArray[np.uint8]) -> Action | None:
        """The next action; None: hover without recognising."""
        if self._holding:
            return Action.STAY
        if self._step_back:
            self._holding = True
            return Action.BACKWARD
        boxes = self._detect(frame)
        if not boxes:
            if not self.search:
                return None
            return Action.RIGHT if self.setup == 2 else Action.FORWARD
        x1, _, x2, _ = boxes[0]
        offset = (x1 + x2) / 2 - 0.5
        if self.setup == 2 and abs(offset) > self.CENTER_TOLERANCE:
            # A face right of centre is seen from the person's left: move to the drone's left.
            return Action.LEFT if offset > 0 else Action.RIGHT
        if self._recognize_next:
            self._recognize_next = False
            return Action.STAY
        self._recognize_next = True
        return Action.FORWARD

    def recognized(self, confidence: float) -> None:
        if self._holding:
            return
        if confidence > self._best:
            self._best = confidence
            return
        if self._best > 0:
            # It fell after a forward step: step back to the best pose and hold there.
            self._step_back = True
