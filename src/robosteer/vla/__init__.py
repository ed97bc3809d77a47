"""The frozen token-action VLA lever: steer an OpenVLA-style policy without touching its weights.

=====================  =======================================================================================
``action_tokenizer``   OpenVLA's action tokens: 256 uniform bins over [-1, 1] on the last 256 vocabulary ids,
                       per-dimension q01 / q99 (un)normalisation, the binarised gripper
``soft_prompt``        :class:`SoftPromptModule`: K x d vectors added to the first K text embeddings (eq. 5)
``prefix``             :class:`AttentionPrefix`: per-layer learned K / V prepended inside attention (eq. 8)
``diagnostic``         the initial-state variance diagnostic: per-state success, the variance the state
                       explains (ICC), a batch's spread by chance alone (section 4.3.2)
=====================  =======================================================================================

Equations are those of "Lightweight Adaptation of Pretrained Robot Manipulation Systems", section 4.2.
"""
