"""Training stages of DynVLA, one ``main(config, workdir)`` each (paper Section 3).

``tokenizer``  stage 1: the Dynamics Tokenizer (Section 3.1): train, evaluate on val, figures.
"""
