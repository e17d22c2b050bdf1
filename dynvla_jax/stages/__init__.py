"""Training stages of DynVLA, one ``main(config, workdir)`` each (paper Section 3).

``tokenizer``  stage 1: the Dynamics Tokenizer (Section 3.1): train, evaluate on val, figures.
``sft``        stage 2: SFT of the policy on Dynamics CoT (Section 3.2): data, train, PDMS evaluation.
``ego_mlp``    NAVSIM's ego-status MLP baseline (ego state + command -> trajectory, no images).
"""
