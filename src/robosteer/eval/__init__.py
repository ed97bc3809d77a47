from robosteer.eval.evaluator import EvalSpec, evaluate, summarize, write_json
from robosteer.eval.stats import mean_std, wilson

__all__ = ["EvalSpec", "evaluate", "mean_std", "summarize", "wilson", "write_json"]
