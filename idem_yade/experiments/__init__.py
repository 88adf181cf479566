"""Experiments: the paper's set-ups as parameter dataclasses that build a scene.

Contract: a setup is a frozen dataclass of physical parameters in SI units (Table 1
defaults: stiffness N/m, strength Pa, density kg/m³, sizes m, speeds m/s, the time step
s) and a few counts (voxels across a grain, steps between checks and outputs).
``setup.build()`` returns a :class:`~idem_yade.mechanics.Scene` with the grains and walls
placed without overlap in the world frame. :func:`setup_from_dict` builds one by name
from text values (command line, ``yade-batch`` tables) and names any bad parameter.

Modules: :mod:`~idem_yade.experiments.setups` (the paper's set-ups),
:mod:`~idem_yade.experiments.plates` (your own grain image between plates),
:mod:`~idem_yade.experiments.oedometer` (a crushable pack in an oedometer, from a grading
or a labelled CT image), :mod:`~idem_yade.experiments.packing` (packing grains into a
box without overlaps to a stated porosity) and :mod:`~idem_yade.experiments.seating`
(seating a stack placed touching, at rest under a preload, before the loading).
"""

from .oedometer import OedometerSetup, Stage
from .packing import PackingReport, pack_box, settle_box
from .plates import PlatesSetup
from .seating import SeatingReport, seat_stack
from .setups import SingleSphereSetup, ThreeParticleSetup, convert_param, place_on_top, setup_from_dict

__all__ = ["ThreeParticleSetup", "SingleSphereSetup", "PlatesSetup", "OedometerSetup", "Stage", "PackingReport", "pack_box",
           "settle_box", "SeatingReport", "seat_stack", "setup_from_dict", "convert_param", "place_on_top"]
