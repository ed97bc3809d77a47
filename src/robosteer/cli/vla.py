"""robosteer vla: the frozen token-action VLA (build, clone, train a steering module, evaluate, diagnose)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import typer
from rich.table import Table

from robosteer.cli.common import DEVICES_HELP, _launch, _out_path, _say, _train_with_progress, console, vla_app
from robosteer.config import config_options
from robosteer.errors import RobosteerError
from robosteer.vla.config import BCConfig, VLATrainConfig


def _goal_tasks(text: str, suite: Any = None) -> list[int]:
    from robosteer.envs.suites import MEMTABLE

    return (suite or MEMTABLE).parse_tasks(text)


def _goal_states(text: str, suite: Any = None) -> list[int]:
    from robosteer.envs.registry import parse_seed_range
    from robosteer.envs.suites import MEMTABLE

    check_state = (suite or MEMTABLE).check_state

    try:
        ranges = [parse_seed_range(part) for part in text.split(",")]
    except RobosteerError:
        raise RobosteerError(f"bad --states {text!r}: expected A-B or A, comma-separated (e.g. 0-49 or 0-9,20)") from None
    return [check_state(s) for r in ranges for s in r]


def _print_vla_eval(res: dict) -> None:
    table = Table(title=f"{res.get('policy', 'policy')}: {res['episodes']} episodes")
    for col in ("id", "task", "SR", "95% CI", "episodes"):
        table.add_column(col)
    for r in sorted(res["tasks"], key=lambda r: -r["rate"]):
        table.add_row(str(r["id"]), r["instruction"], f"{r['rate']:.0%}", f"[{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]",
                      str(r["episodes"]))
    table.add_row("", "overall", f"{res['rate']:.1%}", f"[{res['ci95'][0]:.3f}, {res['ci95'][1]:.3f}]",
                  str(res["episodes"]))
    console.print(table)


def _suite(policy: Path, name: Optional[str]) -> Any:
    """``--suite NAME``, else the suite the policy folder was cloned on (``suite.json``; MemTable-Goal)."""
    from robosteer.envs.suites import get_suite, suite_of

    return get_suite(name) if name else suite_of(policy)


SUITE_HELP = ("Goal suite: memtable, metaworld, or a LIBERO suite (libero_goal, ...; OpenVLA's conventions). "
              "Default: the policy folder's (suite.json), else memtable.")


def _load_policy(policy: Path, soft_prompt: Optional[Path], prefix: Optional[Path], trust_remote_code: bool,
                 unnorm_key: Optional[str] = None, suite: Any = None) -> Any:
    from robosteer.vla.policy import VLAPolicy

    if soft_prompt is not None and prefix is not None:
        raise RobosteerError("give --soft-prompt or --prefix, not both")
    prefer = (suite.name, f"{suite.name}_no_noops") if suite is not None and suite.libero else ()
    pol = VLAPolicy.load(policy, trust_remote_code=trust_remote_code, unnorm_key=unnorm_key or None,
                         prefer_keys=prefer)
    if suite is not None and pol.action_dim != suite.action_dim:
        raise RobosteerError(f"{policy} acts in {pol.action_dim} dimensions; {suite.name}'s env takes "
                             f"{suite.action_dim} (choose its suite with --suite)")
    if soft_prompt is not None or prefix is not None:
        from robosteer.vla.modules import load_module

        load_module(soft_prompt or prefix, pol)
    return pol


@vla_app.command("tiny")
def vla_tiny(
    out: Path = typer.Option(..., "--out", help="Folder to write (a random-weight policy; `vla bc` trains one)."),
    hidden: int = typer.Option(64, "--hidden", min=8),
    layers: int = typer.Option(2, "--layers", min=1),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """Write the embedded VLA with random weights: Llama + patch encoder, tokenizer, action statistics."""
    from robosteer.envs.memtable.goal import GOAL_TASKS
    from robosteer.vla.action_tokenizer import ActionStats
    from robosteer.vla.policy import TinyVLASpec, VLAPolicy, build_tiny_vla

    if (out / "config.json").exists():
        raise RobosteerError(f"{out} already holds a policy; choose a new --out")
    model, tok = build_tiny_vla([t.instruction for t in GOAL_TASKS], TinyVLASpec(hidden=hidden, layers=layers), seed)
    VLAPolicy(model, tok, ActionStats([-1.0, -1.0, 0.0], [1.0, 1.0, 1.0], [True, True, False])).save(out)
    console.print(f"tiny VLA (random weights, {sum(p.numel() for p in model.parameters()):,} parameters) written to "
                  f"{out}")


@vla_app.command("bc")
@config_options(BCConfig)
def vla_bc(
    out: Path = typer.Option(..., "--out", help="Policy folder to write (Hugging Face layout)."),
    overrides: dict = None,
) -> None:
    """Behaviour-clone the tiny VLA on expert demonstrations of a goal suite (MemTable-Goal, or MetaWorld tasks
    with --suite metaworld; training states), save it frozen, and write its per-task table on the 50
    evaluation states (tasks.md, eval.json)."""
    from robosteer.vla.bc import train_bc

    cfg = BCConfig(**{k: v for k, v in (overrides or {}).items() if v is not None})
    info = train_bc(cfg, out, progress=console.is_terminal)
    nll = ", ".join(f"{v:.2f}" for v in info["heldout_nll_per_dim"])
    console.print(f"{out}: {info['demos']} demonstrations, loss {info['final_loss']:.3f}, held-out NLL per action "
                  f"dimension [{nll}] nats, {info['train_seconds']:.0f}s")
    if "eval" in info:
        console.print((out / "tasks.md").read_text())


@vla_app.command("train")
@config_options(VLATrainConfig, skip=("policy", "threads", "device"),
                flags={"k": ("--k", "-k"), "rollouts": ("--rollouts", "-n")})
def vla_train(
    out: Path = typer.Option(..., "--out", help="Run folder, e.g. runs/vla-prompt."),
    policy: Optional[Path] = typer.Option(None, "--policy", help="Frozen policy folder (`vla bc`)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last checkpoint."),
    threads: int = typer.Option(0, "--threads", min=0, help="Torch threads (0: torch's default)."),
    device: Optional[str] = typer.Option(None, "--device", help="cpu | cuda | auto (default: cpu)."),
    devices: int = typer.Option(1, "--devices", help=DEVICES_HELP),
    overrides: dict = None,
) -> None:
    """GRPO with binary reward on a soft prompt or an attention prefix of a frozen VLA (training states
    only); metrics.jsonl, checkpoints, exact --resume. Every VLATrainConfig field is an option."""
    _launch(devices, out)
    from robosteer.config import apply
    from robosteer.runs import read_config
    from robosteer.vla.trainer import PLACEMENT, train_vla

    over = {k: v for k, v in (overrides or {}).items() if v is not None}
    place = {"threads": threads, **({"device": device} if device else {})}
    if resume and (out / "config.json").exists():
        cfg = apply(VLATrainConfig(**read_config(out)), {**{k: v for k, v in over.items() if k in PLACEMENT}, **place})
    else:
        if policy is None:
            raise RobosteerError("--policy is required (a folder written by `robosteer vla bc`)")
        over = {**over, "module": over.get("module", "soft_prompt").replace("-", "_")}
        cfg = apply(VLATrainConfig(), {**over, "policy": str(policy), **place})
    cfg.check()

    def info(m: dict) -> str:
        return (f"train SR {m['train_success']:.2f} kept {m['groups_kept']} groups, {m['episodes_drawn']} drawn, "
                f"|g| {m['grad_norm']:.3g}" + (f" | eval SR {m['eval/rate']:.2f}" if "eval/rate" in m else ""))

    res = _train_with_progress(f"vla {cfg.module}", cfg.steps, info,
                               lambda p: train_vla(cfg, out, resume=resume, progress=p), log_every_step=True)
    _say(f"{out}: step {res['step']} in {res['wall_s']:.0f}s; module {out / 'last'}")


@vla_app.command("eval")
def vla_eval(
    policy: Path = typer.Option(..., "--policy", help="Policy folder (`vla bc`, `vla tiny`, or one with its own modeling code)."),
    soft_prompt: Optional[Path] = typer.Option(None, "--soft-prompt", help="A trained soft prompt to attach."),
    prefix: Optional[Path] = typer.Option(None, "--prefix", help="A trained attention prefix to attach."),
    tasks_: str = typer.Option("all", "--tasks", help="Goal tasks: all, or ids / names, comma-separated."),
    states: str = typer.Option("0-49", "--states", help="Initial states (0-49 are the evaluation states)."),
    trials: int = typer.Option(1, "--trials", min=1, help="Trials per state (each its own seed)."),
    temperature: float = typer.Option(1.0, "--temperature", min=0.0, help="Sampling temperature (0: greedy)."),
    trust_remote_code: bool = typer.Option(False, "--trust-remote-code", help="Run a checkpoint's own modeling code."),
    unnorm_key: Optional[str] = typer.Option(None, "--unnorm-key", help="An OpenVLA-style folder's dataset whose "
                                                                         "action statistics to use "
                                                                         "(a LIBERO suite: its own by default)."),
    suite_name: Optional[str] = typer.Option(None, "--suite", help=SUITE_HELP),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write per-episode outcomes (for `robosteer compare`)."),
) -> None:
    """Success per task with Wilson intervals over tasks x states x trials; --json pairs with `robosteer compare`."""
    from robosteer.vla.evaluate import evaluate_policy, write_eval

    out = _out_path(json_path, ".json")
    suite = _suite(policy, suite_name)
    task_ids, state_ids = _goal_tasks(tasks_, suite), _goal_states(states, suite)
    pol = _load_policy(policy, soft_prompt, prefix, trust_remote_code, unnorm_key, suite)
    res = evaluate_policy(pol, task_ids, state_ids, trials, sample=temperature > 0, temperature=temperature,
                          progress=console.is_terminal, suite=suite)
    res["policy"] = str(policy) + (f" + {soft_prompt or prefix}" if (soft_prompt or prefix) else "")
    res["planner"] = res["policy"]
    _print_vla_eval(res)
    if out is not None:
        write_eval(res, out)
        console.print(f"wrote {out}")


@vla_app.command("states")
def vla_states(
    policy: Path = typer.Option(..., "--policy", help="Policy folder."),
    task: str = typer.Option(..., "--task", help="One goal task (id or name)."),
    states: int = typer.Option(50, "--states", min=1, help="How many states (the first N of the split)."),
    split: str = typer.Option("eval", "--split", help="eval: evaluation states 0..N-1; train: training states "
                                                    "(what a curriculum must read)."),
    trials: int = typer.Option(10, "--trials", min=2, help="Trials per state."),
    batch_rollouts: int = typer.Option(8, "--batch", min=1, help="Rollouts per GRPO batch, for the chance spread."),
    temperature: float = typer.Option(1.0, "--temperature", min=0.0),
    soft_prompt: Optional[Path] = typer.Option(None, "--soft-prompt"),
    prefix: Optional[Path] = typer.Option(None, "--prefix"),
    trust_remote_code: bool = typer.Option(False, "--trust-remote-code"),
    unnorm_key: Optional[str] = typer.Option(None, "--unnorm-key"),
    suite_name: Optional[str] = typer.Option(None, "--suite", help=SUITE_HELP),
    out: Path = typer.Option(Path("runs/states"), "--out", help="Folder for states.json and the bar plot."),
) -> None:
    """The initial-state variance diagnostic: per-state success (Wilson), the share of reward variance the
    state explains (ICC), and how far an N-rollout batch's success moves by which states it drew."""
    from robosteer.vla.states import write_state_diagnostic

    suite = _suite(policy, suite_name)
    t = _goal_tasks(task, suite)
    if len(t) != 1:
        raise RobosteerError("--task takes one goal task")
    if split not in ("eval", "train"):
        raise RobosteerError(f"unknown --split {split!r}; choose eval or train")
    if split == "eval" and states > suite.n_eval_states:
        raise RobosteerError(f"--states {states}: there are {suite.n_eval_states} evaluation states")
    ids = list(range(states)) if split == "eval" else [suite.check_state(suite.train_start + i) for i in range(states)]
    pol = _load_policy(policy, soft_prompt, prefix, trust_remote_code, unnorm_key, suite)
    res = write_state_diagnostic(pol, t[0], ids, trials, batch_rollouts, temperature, out,
                                 progress=console.is_terminal, suite=suite)
    v, s = res["variance"], res["batch_spread"]
    console.print(f"{res['task']}: SR {res['rate']:.1%} over {res['episodes']} episodes; per-state SR "
                  f"{res['state_min']:.0%}..{res['state_max']:.0%}; ICC {v['icc']:.2f}; a batch of "
                  f"{batch_rollouts} rollouts moves {s['p05']:.0%}..{s['p95']:.0%} by the states drawn alone")
    console.print(f"wrote {out / 'states.json'} and {out / 'states.png'}")
