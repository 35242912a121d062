"""Offline imitation algorithms on imitate-data datasets: ReCOIL (as released and run for Table 1;
the literal Eq. 15 as an ablation),
IV-Learn, the baselines SMODICE, ORIL, RCE and IQ-Learn, and behaviour cloning, all trained by
one loop.

    from imitate_data import load_dataset
    from agents import train
    history = train("recoil", load_dataset("hopper-random+expert"), steps=100_000, seed=0)
"""
from agents.algorithm import Algorithm
from agents.loop import train
from agents.registry import ALGORITHMS

__all__ = ["ALGORITHMS", "Algorithm", "train"]
