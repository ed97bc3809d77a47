"""Evaluation: the streaming evaluator (:mod:`.evaluator`), Wilson intervals and paired tests (:mod:`.stats`,
pure arithmetic that any layer may use), the paired comparison of two evaluation files (:mod:`.compare`), the
shifted-coordinate probe (:mod:`.probe`), diagnostics (:mod:`.diagnostics`) and episode videos (:mod:`.video`).
Import the module you need; this package imports nothing, so ``robosteer.eval.stats`` stays light."""
