"""
IQN's speed-ups, behind one seam (:class:`FastUpdates`, a base class of :class:`~sb3_guider.iqn.IQN`): the explicit
backward (:mod:`~sb3_guider.iqn.fast.explicit_backward`, on by default), the compiled update (``compile_update``)
and the learner process (:mod:`~sb3_guider.iqn.fast.learner_process`). ``IQN.train()`` itself is the plain autograd
update; these do the same update in less time (``docs/performance.md``).
"""

from sb3_guider.iqn.fast.updates import FastUpdates

__all__ = ["FastUpdates"]
