"""The docs cite measurements by the JSON that holds them: every cited `benchmarks/results/*.json` must exist."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DOCS = [ROOT / "README.md", ROOT / "benchmarks" / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]

# .json names the docs mention that are not measurements: files robosteer writes into run, model and study
# folders, files of a Hugging Face folder, and the placeholder names of example commands
NOT_RESULTS = {"config", "metrics", "run", "study", "states", "action_stats", "suite", "module", "bc_config",
               "preprocessor_config", "generation_config", "tokenizer", "tokenizer_config", "A", "B", "grpo", "sft",
               "dataset_statistics"}
NAME = re.compile(r"(?<![\w./-])((?:[\w.-]+/)*)([\w.-]+)\.json\b")


def cited() -> dict[str, list[str]]:
    """Result file name -> the docs that cite it. A name counts when it stands bare or under `results/`
    (`benchmarks/results/x.json`, `results/x.json`, `x.json`); paths into run folders (`runs/...`, `$OUT/...`)
    are outputs of the commands shown, not citations."""
    out: dict[str, list[str]] = {}
    for doc in DOCS:
        for m in NAME.finditer(doc.read_text()):
            folder, name = m.group(1), m.group(2)
            if folder and not folder.endswith("results/"):
                continue
            if name in NOT_RESULTS:
                continue
            out.setdefault(name, []).append(str(doc.relative_to(ROOT)))
    return out


def test_the_citation_scan_finds_the_known_results():
    names = cited()
    assert {"rl_speed", "hf_planner_h100_b64_compiled", "vla"} <= set(names)  # path, bare and results/ forms
    assert "ddim-nr" not in names  # runs/mw-grid/ddim-nr.json is a command's output


def test_every_cited_result_file_is_in_the_tree():
    missing = {f"{n}.json": sorted(set(docs)) for n, docs in cited().items() if not (RESULTS / f"{n}.json").is_file()}
    assert not missing, f"docs cite result files that are not in benchmarks/results/: {missing}"
