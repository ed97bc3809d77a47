"""The frozen token-action VLA lever: steer an OpenVLA-style policy without touching its weights.

=====================  =======================================================================================
``policy``             the embedded OpenVLA-shaped VLA (Llama + patch encoder) and :class:`VLAPolicy`, the
                       interface the trainers and the evaluator use (encode, act, logprobs, save / load)
``remote``             local checkpoints that ship their own modeling code (``trust_remote_code``)
``action_tokenizer``   OpenVLA's action tokens: 256 uniform bins over [-1, 1] on the last 256 vocabulary ids,
                       per-dimension q01 / q99 (un)normalisation, the binarised gripper
``soft_prompt``        :class:`SoftPromptModule`: K x d vectors added to the first K text embeddings (eq. 5)
``prefix``             :class:`AttentionPrefix`: per-layer learned K / V prepended inside attention (eq. 8)
``modules``            steering-module folders: make, save, load (refusing another model size)
``rollout``            seeded policy and expert episodes in a vectorised control-level env
``evaluate``           tasks x states x trials with Wilson intervals, outcomes for ``robosteer compare``
``config``, ``bc``     behaviour cloning of the embedded VLA on MemTable-Goal expert demonstrations
``diagnostic``         the initial-state variance diagnostic: per-state success, the variance the state
                       explains (ICC), a batch's spread by chance alone (section 4.3.2)
``states``             that diagnostic run on a policy and written out (JSON, sorted bar plot)
=====================  =======================================================================================

Equations are those of "Lightweight Adaptation of Pretrained Robot Manipulation Systems", section 4.2.
"""
