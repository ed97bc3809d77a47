from robosteer.planners import scripted  # noqa: F401  (registers oracle, memoryless, none)
from robosteer.planners.base import PLANNERS, Completion, Planner, PlannerRequest, load_planner, make_planner, register_planner
from robosteer.planners.contract import INVALID_KINDS, ParsedOutput, format_output, parse_output

__all__ = [
    "PLANNERS", "Completion", "Planner", "PlannerRequest", "load_planner", "make_planner", "register_planner",
    "INVALID_KINDS", "ParsedOutput", "format_output", "parse_output",
]
