"""Running an experiment: Algorithm 1 around any host, and the one assembly of a run.

Contract: :mod:`~idem_yade.runner.loop` holds Algorithm 1 (:class:`Simulation`: advance,
record, check breakage, replace) over any host; :mod:`~idem_yade.runner.assembly` holds
the one assembly of a run (:func:`assemble`, :func:`assemble_resume`: set-up → scene →
host → programme → outputs → checkpoints → resume) that the CLI, the Python API
(:func:`run`, :func:`resume`) and the YADE scripts call; :mod:`~idem_yade.runner.yade_script`
is the YADE scripts' driver, imported only inside the ``yade`` executable (it imports
``yade``), and so not imported here.
"""

from .assembly import (Run, StandaloneHosting, assemble, assemble_resume, build_scene, print_progress,
                       read_resume_state, resume, resume_standalone, run, run_oedometer, run_params, run_standalone,
                       run_yade)
from .loop import BreakEvent, Fines, Simulation, breakage_config, check_steps

__all__ = ["run", "resume", "Simulation", "run_standalone", "run_oedometer", "run_yade", "resume_standalone",
           "read_resume_state", "build_scene", "run_params", "print_progress", "breakage_config", "check_steps",
           "BreakEvent", "Fines", "assemble", "assemble_resume", "Run", "StandaloneHosting"]
