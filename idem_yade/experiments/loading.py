"""The loading programme of an oedometer over any host: stages of strain or stress control, with breakage and outputs.

Contract: :class:`OedometerRun` drives a packed sample (an
:class:`~idem_yade.experiments.oedometer.OedometerSetup`'s scene, in the standalone
engine or in YADE) through the setup's :class:`~idem_yade.experiments.oedometer.Stage`
sequence. Each stage sets the top wall's control through the host's public calls
(``set_wall_velocity`` for strain control, ``set_wall_target`` for a servo to a vertical
stress) and runs Algorithm 1 (a :class:`idem_yade.runner.loop.Simulation` it is given:
advance, record, check breakage, replace) one output interval at a time, until the stage's end (a strain
reached, a stress held, a stress fallen to on unloading) or its step budget. Besides the
run's ``series``, every output row writes one row of the ``oedometer`` table of the same
``timeseries.h5`` (:data:`OEDOMETER_COLUMNS`): the quantities read off an oedometer test
of crushable sand (:mod:`idem_yade.results.pack`). Units are SI.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time as _time

import numpy as np

from ..results import analysis as _an
from ..results import pack as _pack

__all__ = ["OedometerRun", "OEDOMETER_COLUMNS", "OEDOMETER_UNITS", "GRADING_SIZES", "oedometer_params"]

log = logging.getLogger(__name__)

#: Columns of the ``oedometer`` table (one row per ``series`` row), SI units.
OEDOMETER_COLUMNS = {
    "step": "step of the row (the same as the series row)",
    "time": "s",
    "stage": "index of the loading stage (setup.stages())",
    "height": "sample height H, distance from the base to the top wall, m",
    "axial_strain": "(H0 - H) / H0, compression positive",
    "sigma_v": "vertical stress on the top wall, Pa",
    "sigma_bottom": "vertical stress on the base, Pa",
    "sigma_h": "mean horizontal stress on the side walls, Pa",
    "void_ratio": "e = (A H - V_s) / V_s, V_s the solids' volume (grains + fines)",
    "porosity": "1 - V_s / (A H)",
    "coordination_number": "grain-grain contacts per grain (walls left out)",
    "mechanical_coordination_number": "the same without rattlers (Thornton 2000)",
    "top_velocity": "speed of the top wall into the sample, m/s",
    "strain_rate": "top-wall speed / H, 1/s",
    "inertial_number": "I = strain_rate d50 sqrt(rho / sigma_v) (quasi-static below ~1e-3)",
    "kinetic_energy": "J",
    "wall_work": "work of all walls on the grains since the start of the loading, J",
    "kinetic_to_work": "kinetic_energy / wall_work",
    "grain_count": "grains now",
    "broken": "original grains broken so far",
    "mass_grains": "kg",
    "mass_fines": "kg, mass carried away by fines (below the minimum fragment; the run's fines account)",
    "mass_initial": "kg",
    "relative_breakage": "Einav's B_r (results.analysis.relative_breakage, from the minimum fragment up)",
    "d10": "m, by mass", "d50": "m, by mass", "d60": "m, by mass",
    "grading": "cumulative mass fraction finer than each of the GRADING_SIZES (attribute), (S,)",
}

#: The ``units`` attribute of each column of the ``oedometer`` table ("1": dimensionless, "—": an index or count).
OEDOMETER_UNITS = {
    "step": "—", "time": "s", "stage": "—", "height": "m", "axial_strain": "1", "sigma_v": "Pa", "sigma_bottom": "Pa",
    "sigma_h": "Pa", "void_ratio": "1", "porosity": "1", "coordination_number": "1",
    "mechanical_coordination_number": "1", "top_velocity": "m/s", "strain_rate": "1/s", "inertial_number": "1",
    "kinetic_energy": "J", "wall_work": "J", "kinetic_to_work": "1", "grain_count": "—", "broken": "—",
    "mass_grains": "kg", "mass_fines": "kg", "mass_initial": "kg", "relative_breakage": "1", "d10": "m",
    "d50": "m", "d60": "m", "grading": "1",
}

#: Number of sizes the grading curve is recorded at (log-spaced from the smallest
#: resolvable fragment to the largest initial grain; stored as the ``sizes`` attribute).
GRADING_SIZES = 48


class _Recorder:
    """The run's Recorder, with the oedometer row written after each ``series`` row."""

    def __init__(self, recorder, run):
        self.recorder = recorder
        self.run = run

    def wants(self, step, time=None):
        return self.recorder.wants(step, time)

    def record(self, snapshot, particles=None, **kw):
        before = self.recorder.last_row_step
        wrote = self.recorder.record(snapshot, particles, **kw)
        if self.recorder.last_row_step != before:
            self.recorder.record_extra("oedometer", self.run.measure(snapshot), units=OEDOMETER_UNITS)
        return wrote

    def record_event(self, *a, **kw):
        return self.recorder.record_event(*a, **kw)

    def __getattr__(self, name):  # everything else is the Recorder's
        return getattr(self.recorder, name)


class OedometerRun:
    """An oedometer's loading programme over a host (see the module docstring).

    Parameters
    ----------
    sim : Simulation
        Algorithm 1 over the host of the packed scene
        (:class:`~idem_yade.hosts.standalone.StandaloneHost` or
        :class:`~idem_yade.hosts.yade_host.YadeSimHost`, whose ``top_wall`` and
        ``bottom_wall`` are the scene's), with its breakage config, cadences, recorder
        and progress; :meth:`run` runs it one interval at a time (its ``n_steps`` is set
        as it goes).
    setup : OedometerSetup
    max_steps : int or None
        Stop the whole programme after this many steps (a short run).

    Attributes
    ----------
    sim : Simulation
        The Algorithm-1 loop (``sim.events``: the breakages).
    rows : list of dict
        The oedometer rows measured so far (as written to the ``oedometer`` table).
    stage_ends : list of int
        Index in :attr:`rows` of the last row of each finished stage.
    """

    def __init__(self, sim, setup, *, max_steps=None):
        host = sim.host
        self.host = host
        self.setup = setup
        self.stages = setup.stages()
        self.max_steps = None if max_steps is None else int(max_steps)
        ids, pos, normal, vel, force = host.wall_state()
        self._walls = {int(i): k for k, i in enumerate(ids)}
        if host.top_wall is None or host.bottom_wall is None:
            raise ValueError("an oedometer needs its top and bottom walls named (Scene.top_wall, bottom_wall)")
        side = [k for i, k in self._walls.items() if i not in (host.top_wall, host.bottom_wall)]
        xs = sorted(float(pos[k, 0]) for k in side if abs(normal[k, 0]) > 0.5)
        ys = sorted(float(pos[k, 1]) for k in side if abs(normal[k, 1]) > 0.5)
        if len(xs) != 2 or len(ys) != 2:
            raise ValueError("an oedometer needs four side walls, two normal to x and two normal to y")
        self.area = (xs[1] - xs[0]) * (ys[1] - ys[0])
        self._side = side
        self._side_area = [(ys[1] - ys[0]) if abs(normal[k, 0]) > 0.5 else (xs[1] - xs[0]) for k in side]
        self.height0 = self._height(pos, normal)
        views = host.bodies()
        self.mass_initial = float(sum(v.particle.mass for v in views))
        self.density = float(setup.density)
        self.solid_volume = self.mass_initial / self.density
        d = np.array([v.particle.equivalent_diameter for v in views])
        m = np.array([v.particle.mass for v in views])
        self.d50 = _pack.percentile_size(d, m, 0.5)
        # the grading's range: the minimum fragment (the finest class; fines below it) to the
        # largest original grain, as the run's own B_r (results.analysis.relative_breakage)
        if sim.min_size is not None:
            self.d_min = float(sim.min_size)
        else:
            h = min(float(v.particle.voxel_size) for v in views)
            self.d_min = (6.0 * int(getattr(setup, "min_fragment_voxels", 64)) / math.pi) ** (1.0 / 3.0) * h
        self.d_max = float(d.max())
        self.d0, self.m0 = d, m
        self.sizes = np.geomspace(self.d_min, self.d_max * 1.05, GRADING_SIZES)
        self.grading0 = _an.grading_curve(d, m, self.sizes)
        self._work0 = sum(host.wall_work().values())
        self.rows = []
        self.stage_ends = []
        self.stage = 0
        self.sim = sim
        self._start = host.step
        # progress lines come from the programme (strain, stress, stage), not from each interval
        self.progress = sim.progress
        self.progress_seconds = float(sim.progress_seconds)
        sim.progress = None
        self.recorder = None
        self.checkpointer = None
        self._position = None  # (stage, steps done in it, calm rows) where a resumed run goes on
        self._done = self._calm = 0
        sim.parts["oedometer"] = self
        if sim.recorder is not None:
            self.attach(sim.recorder)

    # ------------------------------------------------------------------ checkpoints
    #: What ``__init__`` measured on the packed sample (a resumed run holds fragments, so
    #: these are restored, not measured again), and the rows and stage ends so far.
    _MEASURED = ("_walls", "area", "_side", "_side_area", "height0", "mass_initial", "density", "solid_volume",
                 "d50", "d_min", "d_max", "d0", "m0", "sizes", "grading0", "_work0", "_start", "stage_ends")

    def get_state(self):
        """The programme's state for a checkpoint: where it is (stage, steps done in the stage,
        calm rows of a stress stage), what it measured on the packed sample, and its rows
        (by column)."""
        rows = {k: np.array([r[k] for r in self.rows]) for k in self.rows[0]} if self.rows else {}
        return {"position": {"stage": int(self.stage), "done": int(self._done), "calm": int(self._calm)},
                "measured": {k: getattr(self, k) for k in self._MEASURED}, "rows": rows}

    @classmethod
    def from_state(cls, sim, setup, state, *, max_steps=None):
        """The programme of a checkpoint's ``state`` (:meth:`get_state`) over ``sim`` (restored
        from the same checkpoint); :meth:`run` goes on where it stopped."""
        self = object.__new__(cls)
        self.host = sim.host
        self.setup = setup
        self.stages = setup.stages()
        self.max_steps = None if max_steps is None else int(max_steps)
        for k, v in state["measured"].items():
            setattr(self, k, v)
        self._walls = {int(i): int(k) for i, k in self._walls.items()}
        self.stage_ends = [int(i) for i in self.stage_ends]
        cols = state["rows"]
        n = len(next(iter(cols.values()))) if cols else 0
        self.rows = [{k: (v[j].item() if v.ndim == 1 else v[j].copy()) for k, v in cols.items()} for j in range(n)]
        pos = state["position"]
        self._position = (int(pos["stage"]), int(pos["done"]), int(pos["calm"]))
        self.stage, self._done, self._calm = self._position
        self.sim = sim
        self.progress = sim.progress
        self.progress_seconds = float(sim.progress_seconds)
        sim.progress = None
        self.recorder = None
        self.checkpointer = None
        sim.parts["oedometer"] = self
        if sim.recorder is not None:
            self.attach(sim.recorder)
        return self

    def _write_checkpoint(self, complete=False):
        sim = self.sim
        sim._complete = bool(complete)  # an interval's end is not the run's
        return self.checkpointer.write(sim.get_state(), self.host.step, self.host.time)

    def attach(self, recorder):
        """Write the run's outputs with ``recorder`` (a :class:`~idem_yade.results.output.Recorder`):
        the Simulation records through it, with the ``oedometer`` row after each series row."""
        self.recorder = recorder
        self.sim.recorder = _Recorder(recorder, self)
        attrs = recorder._file.attrs
        attrs["oedometer_grading_sizes"] = self.sizes
        attrs["oedometer_area"] = self.area
        attrs["oedometer_initial_height"] = self.height0
        attrs["oedometer_solid_volume"] = self.solid_volume

    # ------------------------------------------------------------------ geometry
    def _height(self, pos, normal):
        t, b = self._walls[self.host.top_wall], self._walls[self.host.bottom_wall]
        return float((pos[t] - pos[b]) @ normal[b])

    def vertical_stress(self):
        """Stress the grains put on the top wall now, Pa (from the last step)."""
        ids, pos, normal, vel, force = self.host.wall_state()
        t = self._walls[self.host.top_wall]
        return -float(force[t] @ normal[t]) / self.area

    def axial_strain(self):
        ids, pos, normal, vel, force = self.host.wall_state()
        return (self.height0 - self._height(pos, normal)) / self.height0

    # ------------------------------------------------------------------ measures
    def measure(self, s):
        """The ``oedometer`` row of a snapshot (see :data:`OEDOMETER_COLUMNS`)."""
        w = {int(i): k for k, i in enumerate(s.wall_ids)}
        t, b = w[self.host.top_wall], w[self.host.bottom_wall]
        height = float((s.wall_pos[t] - s.wall_pos[b]) @ s.wall_normal[b])
        sigma_v = -float(s.wall_force[t] @ s.wall_normal[t]) / self.area
        sigma_b = -float(s.wall_force[b] @ s.wall_normal[b]) / self.area
        side = [w[int(i)] for i in self._wall_ids_side()]
        sigma_h = float(np.mean([-float(s.wall_force[k] @ s.wall_normal[k]) / (a * height)
                                 for k, a in zip(side, self._side_area)])) if side else math.nan
        speed = float(s.wall_vel[t] @ s.wall_normal[t])
        rate = speed / height
        from ..mechanics.contact import coordination_number

        z = coordination_number(s.contact_pairs, s.contact_wall, s.n_grains)
        zm = coordination_number(s.contact_pairs, s.contact_wall, s.n_grains, mechanical=True)
        ke = _an.kinetic_energy(s.mass, s.inertia, s.quat, s.vel, s.angvel).total
        work = sum(self.host.wall_work().values()) - self._work0
        fines = float(getattr(s, "fines_mass", 0.0) or 0.0)
        d = s.size if getattr(s, "size", None) is not None else _pack.equivalent_diameters(s.mass, self.density)
        grading = _an.grading_curve(d, s.mass, self.sizes, fines_mass=fines)
        br = _an.relative_breakage(d, s.mass, self.d0, self.m0, self.d_min, self.d_max, fines_mass=fines)
        row = {
            "step": int(s.step), "time": float(s.time), "stage": int(self.stage), "height": height,
            "axial_strain": (self.height0 - height) / self.height0, "sigma_v": sigma_v, "sigma_bottom": sigma_b,
            "sigma_h": sigma_h,
            "void_ratio": _pack.void_ratio(self.solid_volume, self.area, height),
            "porosity": _pack.porosity(self.solid_volume, self.area, height),
            "coordination_number": z, "mechanical_coordination_number": zm,
            "top_velocity": speed, "strain_rate": rate,
            "inertial_number": _pack.inertial_number(rate, self.d50, self.density, sigma_v),
            "kinetic_energy": ke, "wall_work": work, "kinetic_to_work": ke / work if work > 0.0 else math.nan,
            "grain_count": int(s.n_grains),
            "broken": int(np.unique(s.original_ids[s.parent_ids != -1]).size),
            "mass_grains": float(s.mass.sum()), "mass_fines": fines, "mass_initial": self.mass_initial,
            "relative_breakage": br,
            "d10": _pack.percentile_size(d, s.mass, 0.1, fines_mass=fines),
            "d50": _pack.percentile_size(d, s.mass, 0.5, fines_mass=fines),
            "d60": _pack.percentile_size(d, s.mass, 0.6, fines_mass=fines),
            "grading": grading,
        }
        self.rows.append(row)
        return row

    def _wall_ids_side(self):
        ids = sorted(self._walls, key=self._walls.get)
        return [ids[k] for k in self._side]

    # ------------------------------------------------------------------ the programme
    def _apply(self, stage):
        top = self.host.top_wall
        ids, pos, normal, vel, force = self.host.wall_state()
        n = normal[self._walls[top]]
        if stage.kind == "strain":
            self.host.set_wall_velocity(top, stage.velocity * n)
        else:
            self.host.set_wall_target(top, stage.stress * self.area, max_speed=stage.max_speed)

    def _chunk(self, stage, done):
        """``(steps, time)`` of the next interval: at most the steps left in the budgets, up to the next
        output row's time or the time a compression stage reaches its strain, s (the host lands on it)."""
        from ..mechanics.timestep import next_on_grid

        step, t = self.host.step, self.host.time
        until = next_on_grid(t, self.sim.output_interval)
        if stage.kind == "strain" and stage.velocity > 0.0:
            left = max(0.0, (stage.until_strain - self.axial_strain()) * self.height0 / stage.velocity)
            until = min(until, t + left)
        n = stage.max_steps - done
        if self.max_steps is not None:
            n = min(n, self._start + self.max_steps - step)
        return max(n, 0), until

    def host_dt(self):
        """The host's time step now, s."""
        return float(self.host.dt)

    def _progress_info(self, stage, done, elapsed):
        """The dict of :func:`idem_yade.runner.assembly.print_progress`, for the programme so far."""
        steps = self.host.step - self._start
        rate = steps / elapsed if elapsed > 0 else math.nan
        left = math.nan
        if stage.kind == "strain" and stage.velocity > 0.0:
            left = max(0.0, (stage.until_strain - self.axial_strain()) * self.height0 / (stage.velocity * self.host_dt()))
        ids, pos, normal, vel, force = self.host.wall_state()
        t = self._walls[self.host.top_wall]
        return {
            "step": self.host.step, "n_steps": self.host.step + (0 if math.isnan(left) else int(left)),
            "time": self.host.time, "top_displacement": self.axial_strain() * self.height0,
            "top_force": -float(force[t] @ normal[t]), "grains": len(self.host.particles()),
            "breakages": len(self.sim.events), "steps_per_second": rate,
            "eta": left / rate if rate > 0 and not math.isnan(left) else math.nan,
        }

    def _finished(self, stage, done, calm):
        if done >= stage.max_steps:
            log.info("stage %r ends at its step budget (%d steps)", stage.label, stage.max_steps)
            return True
        if stage.kind == "strain":
            if stage.velocity > 0.0:
                # (the host lands on the strain's time: within the rounding of the time and the wall's travel)
                return self.axial_strain() >= stage.until_strain * (1.0 - 1e-9) - 1e-12
            return self.vertical_stress() <= stage.until_stress
        return calm >= 3

    def run(self):
        """Run every stage (from where a resumed run stopped); returns the breakage events (``sim.events``).

        With a :attr:`checkpointer` (:class:`~idem_yade.results.checkpoint.Checkpointer`),
        a checkpoint is written between output intervals when one is due, and at the end;
        SIGINT and SIGTERM write one at the end of the interval and stop the run with
        :class:`~idem_yade.results.checkpoint.RunInterrupted`.
        """
        ck = self.checkpointer
        with ck.signals() if ck is not None else contextlib.nullcontext():
            return self._run()

    def _run(self):
        t0 = _time.perf_counter()
        t_last = t0
        sim = self.sim
        ck = self.checkpointer
        resumed = self._position is not None
        first, done0, calm0 = self._position if resumed else (0, 0, 0)
        if not resumed:
            # one step at rest with contact details, so the first row has the pack's contacts
            self.host.advance(1, want_details=True)
            sim.record_now()
        if ck is not None:
            ck.start(self.host.step, self.host.time)
        for k in range(first, len(self.stages)):
            stage = self.stages[k]
            self.stage = k
            if resumed and k == first:
                done, calm = done0, calm0  # the wall's control is in the restored host
            else:
                self._apply(stage)
                done = calm = 0
                log.info("oedometer stage %d: %s", k, stage.label)
            while True:
                self._done, self._calm = done, calm
                if ck is not None and ck.due(self.host.step, self.host.time):
                    self._write_checkpoint()
                    if ck.requested is not None:
                        from ..results.checkpoint import RunInterrupted

                        raise RunInterrupted(ck.requested, self.host.step, ck.path)
                n, until = self._chunk(stage, done)
                if n <= 0:
                    break
                # Strategy: one Simulation over the whole programme, run one interval at a
                # time, so every stage shares Algorithm 1 (checks, replacement, records)
                before = self.host.step
                sim.run_for(n, until=until)
                if self.host.step == before:
                    break  # (the stage's strain is reached to the rounding of the time)
                done += self.host.step - before
                now = _time.perf_counter()
                if self.progress is not None and now - t_last >= self.progress_seconds:
                    t_last = now
                    self.progress(self._progress_info(stage, done, now - t0))
                if stage.kind == "stress":
                    ok = abs(self.vertical_stress() - stage.stress) <= stage.tolerance * stage.stress
                    calm = calm + 1 if ok else 0
                if self._finished(stage, done, calm):
                    break
            self.stage_ends.append(len(self.rows) - 1)
            self._done = self._calm = 0
            if self.max_steps is not None and self.host.step - self._start >= self.max_steps:
                break
        self._position = None
        sim.record_now()  # the last state has a VTK frame too
        if self.recorder is not None:
            self.recorder._file.attrs["oedometer_stage_ends"] = np.array(self.stage_ends, dtype=np.int64)
            self.recorder._file.attrs["oedometer_stage_labels"] = [s.label for s in self.stages]
        if ck is not None:
            self._write_checkpoint(complete=True)  # resume says there is nothing left to do
        log.info("oedometer: %d steps in %.1f s, %d breakages", self.host.step - self._start,
                 _time.perf_counter() - t0, len(sim.events))
        return sim.events


def oedometer_params(setup, scene, params):
    """The run parameters of an oedometer (HDF5 attributes, captions): ``params`` (the setup's) with the box and the packing."""
    params = dict(params)
    lo = np.min([w.point for w in scene.walls.values()], axis=0)
    hi = np.max([w.point for w in scene.walls.values()], axis=0)
    params["domain"] = [lo.tolist(), hi.tolist()]
    rep = scene.info.get("packing")
    if rep is not None:
        params["packing"] = rep.as_dict()
    return params
