"""Controller service logic (Sections III-VI of Herisse et al.): hover eq 8, landing eq 25,
gain condition eq 26, position estimate eqs 34-35, phases. No messaging here; see controller.py."""

from services.controller.commands import parse_key_values
from services.controller.config import ControllerConfig
from services.controller.controller import Controller
from services.controller.outputs import ControllerEvent, ControllerStatus, StepOutput
from services.controller.phases import FailsafeBehaviour, Phase, Transition

__all__ = [
    "Controller",
    "ControllerConfig",
    "ControllerEvent",
    "ControllerStatus",
    "FailsafeBehaviour",
    "Phase",
    "StepOutput",
    "Transition",
    "parse_key_values",
]
