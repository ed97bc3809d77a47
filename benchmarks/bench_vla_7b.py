"""The steering modules on a Llama-7B-shaped frozen language model (OpenVLA-7B's: 32 layers of width 4096, 32
heads, vocabulary 32,064), random bf16 weights, on one GPU: what one GRPO update and one acting step cost with
no module, a soft prompt (K=16) and an attention prefix (16 slots per layer), and the peak GPU memory of each.

* ``update``: teacher-forced log-probs of 7 action tokens for a minibatch of sequences of OpenVLA's length
  (BOS, 256 image-patch positions, a ~20-token prompt, 7 action tokens), backward through the module only;
* ``act``: a prefill of the prompt and 6 KV-cached decode steps (the 7 action tokens) for a batch of episodes.
* ``--grpo-step``: one full step of ``robosteer vla train`` per module through the trainer's own functions
  (``collect``: ``--rollouts`` MemTable-Goal episodes to their ends, then ``grpo_update``) with the same
  frozen LM inside the embedded VLA's model class (a patch encoder at 128 px giving OpenVLA's 256 patch
  tokens, the embedded tokenizer's ids in a 32,064-row vocabulary): its time split into rollouts by part and
  the update, and its peak GPU memory.

The image patches are token positions here (a plain Llama takes ids), which costs what OpenVLA's projected
patches cost. Times are the median of ``--repeats`` after a warm-up, synchronised.

Usage (GPU): python benchmarks/bench_vla_7b.py [--batch 8] [--minibatch 16] [--json benchmarks/results/vla_7b.json]
             python benchmarks/bench_vla_7b.py --grpo-step [--rollouts 16] --json benchmarks/results/vla_7b_grpo.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

SEQ = 1 + 256 + 20  # BOS, patches, prompt
ACTION_TOKENS = 7


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=8, help="Episodes acting together (GRPO's n_rollouts).")
    ap.add_argument("--minibatch", type=int, default=16, help="Sequences per backward pass of the update (also "
                    "--grpo-step's: `vla train --minibatch`).")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--layers", type=int, default=32, help="Fewer for a smoke run.")
    ap.add_argument("--width", type=int, default=4096, help="Smaller for a smoke run (heads of 128).")
    ap.add_argument("--json", default="benchmarks/results/vla_7b.json")
    ap.add_argument("--device", default="cuda", help="cpu runs a smoke check of the code (use --layers 1).")
    ap.add_argument("--grpo-step", action="store_true", help="One full vla-train GRPO step per module instead.")
    ap.add_argument("--rollouts", type=int, default=16, help="--grpo-step: episodes of the step's rollouts.")
    ap.add_argument("--task", default="blue_on_pad", help="--grpo-step: the MemTable-Goal task.")
    ap.add_argument("--act-loop", default="cache", help="--grpo-step: how the policy acts (cache, the loop "
                    "vla_7b_grpo_h200.json was measured with; graph: CUDA graphs of the prefill and decode steps).")
    args = ap.parse_args()
    if args.grpo_step:
        return grpo_steps(args)
    import torch
    from transformers import LlamaConfig, LlamaForCausalLM

    from robosteer.vla.prefix import AttentionPrefix
    from robosteer.vla.soft_prompt import SoftPromptModule

    dev = torch.device(args.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("bench_vla_7b needs a GPU (or --device cpu for a smoke check)")
    cuda = dev.type == "cuda"

    def sync() -> None:
        if cuda:
            torch.cuda.synchronize()
    heads = max(1, args.width // 128)
    cfg = LlamaConfig(hidden_size=args.width, intermediate_size=args.width * 11008 // 4096, num_hidden_layers=args.layers,
                      num_attention_heads=heads, num_key_value_heads=heads, vocab_size=32064, max_position_embeddings=2048,
                      bos_token_id=1, pad_token_id=0, eos_token_id=2)
    cfg._attn_implementation = "sdpa"
    torch.manual_seed(0)
    with torch.device(dev):
        model = LlamaForCausalLM(cfg).to(torch.bfloat16).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    first_action = cfg.vocab_size - 256
    g = torch.Generator(device="cpu").manual_seed(0)

    def ids(b: int, n: int) -> torch.Tensor:
        x = torch.randint(3, first_action, (b, n), generator=g)
        x[:, 0] = 1
        return x.to(dev)

    def timed(fn) -> float:
        fn()
        sync()
        out = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn()
            sync()
            out.append(time.perf_counter() - t0)
        return statistics.median(out)

    prompt = ids(args.batch, SEQ)
    seqs = torch.cat([ids(args.minibatch, SEQ), torch.randint(first_action, cfg.vocab_size, (args.minibatch, ACTION_TOKENS),
                                                              generator=g).to(dev)], 1)

    def update(params: list[torch.Tensor]) -> None:
        logits = model(input_ids=seqs, logits_to_keep=ACTION_TOKENS + 1).logits[:, :-1].float()
        lp = torch.log_softmax(logits[..., first_action:], -1)
        tok = (seqs[:, -ACTION_TOKENS:] - first_action)[..., None]
        loss = -lp.gather(-1, tok).sum()
        if params:
            loss.backward()
            for p in params:
                p.grad = None

    @torch.no_grad()
    def act() -> None:
        out = model(input_ids=prompt, use_cache=True, logits_to_keep=1)
        past = out.past_key_values
        tok = out.logits[:, -1, first_action:].argmax(-1) + first_action
        for _ in range(ACTION_TOKENS - 1):
            out = model(input_ids=tok[:, None], past_key_values=past, use_cache=True)
            past = out.past_key_values
            tok = out.logits[:, -1, first_action:].argmax(-1) + first_action

    rows = []
    for kind in ("none", "soft_prompt", "prefix"):
        mod = None
        if kind == "soft_prompt":
            mod = SoftPromptModule(16, cfg.hidden_size).to(dev).attach(model, 1, 0, first_action)
        elif kind == "prefix":
            mod = AttentionPrefix.for_model(model, 16, gate=True).to(dev).attach(model)
            mod.init_keys(model, input_ids=prompt[:1])
        params = [p for p in mod.parameters()] if mod is not None else []
        if mod is not None:
            with torch.no_grad():
                for p in params:
                    p.normal_(0, 0.02)
        if cuda:
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
        t_up = timed(lambda: update(params)) if params else timed(lambda: update([]))
        peak_up = torch.cuda.max_memory_allocated() if cuda else 0
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        t_act = timed(act)
        peak_act = torch.cuda.max_memory_allocated() if cuda else 0
        n_params = sum(p.numel() for p in params if p.dim() > 1)  # the gate's n_layers scalars aside
        rows.append({"module": kind, "parameters": n_params, "update_s": t_up,
                     "update_seq_per_s": args.minibatch / t_up, "update_peak_gib": peak_up / 2**30,
                     "act_step_s": t_act, "act_episodes_per_s": args.batch / t_act, "act_peak_gib": peak_act / 2**30})
        print(rows[-1], flush=True)
        if mod is not None:
            mod.detach()
    out = {"benchmark": "steering modules on a Llama-7B-shaped LM", "layers": args.layers, "width": args.width, "batch": args.batch,
           "minibatch": args.minibatch, "sequence": SEQ + ACTION_TOKENS, "dtype": "bfloat16",
           "gpu": torch.cuda.get_device_name(0) if cuda else "cpu", "torch": torch.__version__,
           "transformers": __import__("transformers").__version__,
           "model_gib": sum(p.numel() * p.element_size() for p in model.parameters()) / 2**30, "rows": rows}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.json}")


def grpo_steps(args: argparse.Namespace) -> None:
    """One ``vla train`` step per module on the 7B-shaped LM inside the embedded VLA's model class."""
    import torch

    from robosteer.bench.vla import grpo_step
    from robosteer.envs.memtable.goal import GOAL_TASKS
    from robosteer.vla.action_tokenizer import ActionStats
    from robosteer.vla.policy import VLAPolicy, build_tokenizer, tiny_classes

    dev = torch.device(args.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("bench_vla_7b needs a GPU (or --device cpu for a smoke check)")
    cuda = dev.type == "cuda"
    cfg_cls, model_cls = tiny_classes()
    tok = build_tokenizer([t.instruction for t in GOAL_TASKS])
    heads = max(1, args.width // 128)
    text = dict(vocab_size=32064, hidden_size=args.width, intermediate_size=args.width * 11008 // 4096,
                num_hidden_layers=args.layers, num_attention_heads=heads, num_key_value_heads=heads,
                max_position_embeddings=2048, rms_norm_eps=1e-5, tie_word_embeddings=False,
                bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id, pad_token_id=tok.pad_token_id)
    cfg = cfg_cls(text_config=text, image_size=128, patch_size=8, vision_width=1024, action_dim=3)
    torch.manual_seed(0)
    with torch.device(dev):
        model = model_cls(cfg).to(torch.bfloat16).eval()
    policy = VLAPolicy(model, tok, ActionStats([-1.0, -1.0, 0.0], [1.0, 1.0, 1.0], [True, True, False]), dev,
                       act_loop=args.act_loop)
    rows = []
    for kind in ("soft_prompt", "prefix"):
        if cuda:
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
        row = grpo_step(policy, kind, args.task, args.rollouts, sync=torch.cuda.synchronize if cuda else None,
                        minibatch=args.minibatch)
        row["peak_gib"] = torch.cuda.max_memory_allocated() / 2**30 if cuda else 0.0
        rows.append(row)
        print(row, flush=True)
    out = {"benchmark": "one vla-train GRPO step on a Llama-7B-shaped LM", "layers": args.layers,
           "width": args.width, "rollouts": args.rollouts, "task": args.task, "dtype": "bfloat16",
           "patch_tokens": model.num_patches, "gpu": torch.cuda.get_device_name(0) if cuda else "cpu",
           "torch": torch.__version__, "transformers": __import__("transformers").__version__,
           "model_gib": sum(p.numel() * p.element_size() for p in model.parameters()) / 2**30, "rows": rows,
           "minibatch": args.minibatch,
           "command": "python benchmarks/bench_vla_7b.py --grpo-step --rollouts %d --minibatch %d" % (args.rollouts, args.minibatch)}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
