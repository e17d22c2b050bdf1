"""Action tokens of DynVLA: the FAST tokenizer (Pertsch et al. 2025) for 8-pose ego trajectories.

``fast`` fits, encodes, decodes, saves and loads the tokenizer; ``cache`` encodes a whole split once
for SFT / RFT; ``experiment`` is the stage behind ``python -m experiments.fast``; ``synthetic`` makes
kinematic stand-in trajectories for tests. See seeds/000_4e724676378177d8.txt, Sec. 3.2 and App. B.
"""
