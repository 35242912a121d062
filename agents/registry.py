"""``ALGORITHMS``: every algorithm by the name ``train``, ``imitate-train`` and sweeps take."""
from __future__ import annotations

from agents.algorithm import Algorithm
from agents.bc import BC, BCAll
from agents.iqlearn import IQLearn
from agents.ivlearn import IVLearn
from agents.oril import ORIL
from agents.rce import RCE
from agents.recoil import ReCOIL
from agents.recoil_eq15 import ReCOILEq15
from agents.smodice import SMODICE

ALGORITHMS: dict[str, type[Algorithm]] = {
    cls.name: cls for cls in (ReCOIL, ReCOILEq15, IVLearn, SMODICE, ORIL, RCE, IQLearn, BC, BCAll)
}
