"""Offline imitation algorithms on imitate-data datasets: ReCOIL (as released and run for Table 1;
the literal Eq. 15 as an ablation),
IV-Learn, the baselines SMODICE, ORIL, RCE and IQ-Learn, and behaviour cloning, all trained by
one loop.

    from imitate_data import load_dataset
    from agents import train
    history = train("recoil", load_dataset("hopper-random+expert"), steps=100_000, seed=0)
"""
from agents.bc import BC, BCAll
from agents.iqlearn import IQLearn
from agents.ivlearn import IVLearn
from agents.loop import Algorithm, train
from agents.oril import ORIL
from agents.rce import RCE
from agents.recoil import ReCOIL, ReCOILEq15
from agents.smodice import SMODICE

ALGORITHMS: dict[str, type[Algorithm]] = {
    cls.name: cls for cls in (ReCOIL, ReCOILEq15, IVLearn, SMODICE, ORIL, RCE, IQLearn, BC, BCAll)
}

__all__ = ["ALGORITHMS", "Algorithm", "train"]
