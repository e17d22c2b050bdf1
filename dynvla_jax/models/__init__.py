"""Flax Linen modules of dynvla_jax, applied as pure functions (``model.init`` / ``model.apply``).

``layers``              ViT building blocks: patchify / unpatchify, learned position embeddings, pre-LN
                        transformer blocks.
``vq``                  vector quantizer with the straight-through estimator and codebook usage stats.
``dynamics_tokenizer``  the paper's Dynamics Tokenizer (Section 3.1, Appendix B).
"""
