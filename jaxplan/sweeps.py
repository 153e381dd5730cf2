"""Parameter sweeps: many planning cases, one table row each, written to disk as each case finishes.

A sweep runs a target (a task, or its first k movements: "task1:m1") over cases: a full grid of
parameter values or a list of cases. Case keys are movement parameters (params.movement_params
names, for every movement or one with an "mK." prefix) and scene offsets "offset.NAME.x|y|z" (mm,
world frame) of an object or a target. The backend solves cases and yields rows; the driver appends
each row to `DIR/results.csv` (the journal: a case is done when its line is there) and writes it as
a part file of the Parquet dataset `DIR/results.parquet/`. A rerun with the same spec and directory
skips the finished cases (resume); a different spec in the same directory is an error.
"""

import csv
import dataclasses
import hashlib
import inspect
import io
import itertools
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as onp

from .plan_metrics import HAND_METRICS, SCOPES, SYNC_METRICS, flatten, plan_metrics
from .robot import SIDES, load_robot
from .scene import Scene, load_scene, with_offsets
from .params import check_options, movement_params, problem_names
from .tasks import TaskPlanner

TIME_SUFFIX = "_time_s"
"""Columns ending in this hold wall times: the only columns that differ between identical runs."""
PROBLEM_FIELDS = (("status", "int64"), ("objective", "float64"), ("iterations", "int64"),
                  ("max_violation", "float64"), ("added_samples", "int64"), ("solve_time_s", "float64"))
CASE_STATUS = ("solved", "verification-failed", "solver-failed", "error")
SPEC_VERSION = 1


class SweepMismatch(ValueError):
    """The output directory holds a different sweep."""


# --------------------------------------------------------------------------- targets and cases


@dataclasses.dataclass(frozen=True)
class Target:
    """What a case plans: a scene and how many of its movements (all when None)."""

    scene: Scene
    movements: int | None = None

    @property
    def label(self) -> str:
        return self.scene.name + ("" if self.movements is None else f":m{self.movements}")

    @property
    def problem_names(self) -> list:
        return problem_names(self.scene, self.movements)

    @property
    def movement_count(self) -> int:
        return len(self.scene.movements) if self.movements is None else self.movements


def parse_target(target) -> Target:
    """A Target from "task2", "task1:m1" (the first movement only), a scene path, a Scene or a Target."""
    if isinstance(target, Target):
        return target
    if isinstance(target, Scene):
        return Target(target)
    if not isinstance(target, (str, Path)):
        raise ValueError(f"target = {target!r}: expected a task name, 'task:mK', a scene path or a Scene")
    text = str(target)
    movements = None
    head, sep, tail = text.rpartition(":")
    if sep and tail.startswith("m") and tail[1:].isdigit():
        text, movements = head, int(tail[1:])
    scene = load_scene(text)
    n = len(scene.movements)
    if movements is not None and not 1 <= movements <= n:
        raise ValueError(f"target {target!r}: movement m{movements} does not exist; {scene.name} "
                         f"has m1..m{n}")
    return Target(scene, movements)


def grid_cases(grid: dict) -> list:
    """The full grid of a {name: [values]} dict as a list of cases (the last name varies fastest)."""
    if not isinstance(grid, dict) or not grid:
        raise ValueError(f"grid = {grid!r}: expected a non-empty dict of parameter name -> list of values")
    for name, values in grid.items():
        if isinstance(values, (str, bytes)) or not hasattr(values, "__len__") or len(values) == 0:
            raise ValueError(f"grid[{name!r}] = {values!r}: expected a non-empty list of values")
    names = list(grid)
    return [dict(zip(names, combo)) for combo in itertools.product(*(list(grid[n]) for n in names))]


def _plain(v):
    if isinstance(v, (onp.integer,)):
        return int(v)
    if isinstance(v, (onp.floating,)):
        return float(v)
    return v


def split_case(target: Target, case: dict):
    """(scene with the case's offsets, parameter overrides) of a case."""
    offsets, overrides = {}, {}
    for key, value in case.items():
        if key.startswith("offset."):
            parts = key.split(".")
            if len(parts) != 3 or parts[2] not in ("x", "y", "z"):
                raise ValueError(f"case key {key!r}: expected offset.NAME.x, offset.NAME.y or offset.NAME.z")
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise ValueError(f"case key {key!r} = {value!r}: expected a finite number (mm)")
            d = offsets.setdefault(parts[1], [0.0, 0.0, 0.0])
            d["xyz".index(parts[2])] += float(value)
        else:
            overrides[key] = value
    scene = with_offsets(target.scene, offsets) if offsets else target.scene
    return scene, overrides


def check_cases(target: Target, cases) -> list:
    """Validate every case before any solve; returns the cases as plain dicts."""
    if isinstance(cases, dict) or not hasattr(cases, "__len__") or len(cases) == 0:
        raise ValueError(f"cases: expected a non-empty list of dicts, got {cases!r}")
    out = []
    for i, case in enumerate(cases):
        if not isinstance(case, dict):
            raise ValueError(f"case {i} = {case!r}: expected a dict of parameter name -> value")
        case = {str(k): _plain(v) for k, v in case.items()}
        for k in case:
            if not k or not k.isprintable() or any(c.isspace() or c in ',"' for c in k):
                raise ValueError(f"case {i}: key {k!r}: expected a parameter name or offset.NAME.x|y|z "
                                 "(printable, no spaces, commas or quotes)")
        try:
            scene, overrides = split_case(target, case)
            movement_params(scene, overrides)
        except (ValueError, KeyError) as err:
            raise ValueError(f"case {i} {case}: {err}") from None
        out.append(case)
    return out


# --------------------------------------------------------------------------- rows


def columns(target: Target, cases: list, scope: str, sensitivity=()) -> list:
    """[(name, arrow type)] of the sweep table of a target and its cases (and the derivative columns
    of `sensitivity_rows` when parameters are differentiated)."""
    cols = [("case", "int64")]
    names = []
    for c in cases:
        names += [k for k in c if k not in names]
    for n in names:
        ints = all(isinstance(c.get(n), int) for c in cases if n in c)
        cols.append((n, "int64" if ints else "float64"))
    cols += [("status", "string"), ("error", "string"), ("problems_solved", "int64"),
             ("problems", "int64")]
    for p in target.problem_names:
        cols += [(f"{p}.{f}", t) for f, t in PROBLEM_FIELDS]
    cols += [("verification", "string"), ("verification_failures", "int64"),
             ("min_true_distance_mm", "float64"), ("plan_time_s", "float64")]
    segs = ["task"] if scope == "task" else [f"m{i + 1}" for i in range(target.movement_count)]
    for s in segs:
        for side in SIDES:
            cols += [(f"{s}.{side}.{m}", "float64") for m in HAND_METRICS]
        cols += [(f"{s}.sync.{m}", "float64") for m in SYNC_METRICS]
    if sensitivity:
        cols.append(("sensitivity_warnings", "string"))
        for s in segs:
            for who, names in [*((side, HAND_METRICS) for side in SIDES), ("sync", SYNC_METRICS)]:
                cols += [(f"{s}.{who}.{m}.d_{p}", "float64") for m in names for p in sensitivity]
    return cols


SENSITIVITY_SAMPLES = 201
"""Samples of eq. (1) over [0, T] at which the differentiated metrics are computed (differentiate)."""


def check_sensitivity(value) -> list:
    """The parameters of a sweep's sensitivity columns (names of differentiate.PARAMETERS), as a list."""
    from .differentiate import PARAMETERS

    if value is None:
        return []
    names = [value] if isinstance(value, str) else value
    if not isinstance(names, (list, tuple)) or not all(isinstance(k, str) for k in names) \
            or any(k not in PARAMETERS for k in names) or len(set(names)) != len(names):
        raise ValueError(f"sensitivity = {value!r}: expected distinct parameter names among {list(PARAMETERS)}")
    return list(names)


def sensitivity_rows(cases) -> list:
    """The derivative fields of solved cases, [(planner, solutions, overrides, parameters)] -> [row
    dict]: for every movement mK of the plan, d(metric)/d(parameter) of its plan stage at the case's
    solutions (`differentiate.sensitivities`: no re-solve; cases of one problem layout in one vmapped
    call), columns `mK.right.<metric>.d_<parameter>` (left, sync alike), and `sensitivity_warnings`: the
    DegenerateWarning messages of the case (one-sided derivatives), "" when none."""
    import warnings

    from .differentiate import DifferentiableMovement, sensitivities
    from .sensitivity import DegenerateWarning

    movements, lins, rows, owner = [], [], [], []
    for c, (planner, solved, overrides, params) in enumerate(cases):
        notes = []
        for k in range(1, planner.movements + 1):
            mv = DifferentiableMovement(planner, k, params, SENSITIVITY_SAMPLES, solved, overrides)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", DegenerateWarning)
                lins.append(mv.linearizations())
            notes += [f"m{k}: {w.message}" for w in caught if issubclass(w.category, DegenerateWarning)]
            movements.append(mv)
            owner.append(c)
        rows.append({"sensitivity_warnings": "; ".join(notes)})
    for mv, c, (_, jac) in zip(movements, owner, sensitivities(movements, linearizations=lins)):
        rows[c].update({f"m{mv.movement}.{who}.{m}.d_{p}": float(d) for who, ms in jac.items()
                        for m, by in ms.items() for p, d in by.items()})
    return rows


def plan_row(robot, plan, scope: str = "plan") -> dict:
    """The table fields of a planned (and possibly verified) task: statuses, objectives, metrics."""
    row = {"problems": len(plan.problems), "problems_solved": sum(r.success for r in plan.problems)}
    for r in plan.problems:
        row.update({f"{r.name}.status": int(r.status), f"{r.name}.objective": float(r.objective),
                    f"{r.name}.iterations": int(r.iterations),
                    f"{r.name}.max_violation": float(r.max_violation),
                    f"{r.name}.added_samples": int(r.added_samples),
                    f"{r.name}.solve_time_s": float(r.solve_time)})
    rep = plan.verification
    if rep is not None:
        row["verification"] = "passed" if rep["passed"] else "failed"
        row["verification_failures"] = len(rep["failures"])
        row["min_true_distance_mm"] = min((s["true_min_distance_mm"] for s in rep["stages"]), default=None)
    if not plan.all_solved:
        row["status"] = "solver-failed"
        return row
    row["status"] = "verification-failed" if rep is not None and not rep["passed"] else "solved"
    row.update(flatten(plan_metrics(robot, plan, scope)))
    return row


# --------------------------------------------------------------------------- backends


def case_planner(robot, target: Target, case: dict, o: dict, solver: str = "ipopt") -> TaskPlanner:
    """The TaskPlanner of a case with a backend's planner options `o`."""
    scene, overrides = split_case(target, case)
    return TaskPlanner(scene, robot, overrides, o["preset"], o["bounce"], o["collision"], o["refine"],
                       screen=o["screen"], movements=target.movements, start=o["start"],
                       known_optimum=o["known_optimum"], least_distance=o["least_distance"], solver=solver,
                       stop_at_failure=o["stop_at_failure"])


class _PlannerBackend:
    """What the backends share: the planner's options, checked (params.check_options), and the robot."""

    def _configure(self, robot, own: dict, sensitivity=None, **planner):
        check_options(**planner)
        self.opts = {**own, **planner, "robot": str(robot)}
        if sensitivity:  # absent when off: the spec of a sweep without derivatives is as before
            self.opts["sensitivity"] = check_sensitivity(sensitivity)
        self.robot = load_robot(robot)

    def options(self) -> dict:
        return dict(self.opts)

    def _with_sensitivities(self, rows: dict, solved: dict):
        """Add the derivative columns to the rows of solved cases: solved {index: (planner,
        solutions, overrides)}; a failure of the derivative leaves the row, with the reason in error."""
        params = self.opts.get("sensitivity")
        todo = [i for i in solved if params and rows[i].get("status") in ("solved", "verification-failed")]
        if not todo:
            return
        try:
            for i, extra in zip(todo, sensitivity_rows([(*solved[i], params) for i in todo])):
                rows[i].update(extra)
        except KeyboardInterrupt:
            raise
        except Exception as err:
            for i in todo:
                rows[i]["error"] = f"sensitivity: {type(err).__name__}: {err}"


class IpoptBackend(_PlannerBackend):
    """Solves cases one by one with IPOPT (tasks.TaskPlanner), verifies each plan, computes metrics
    (and with `sensitivity=[parameters]` their derivatives at each case's solutions, `sensitivity_rows`).

    A case that raises (an unreachable target, say) gives a row with status "error" and the message;
    an IPOPT failure gives status "solver-failed" with each problem's status. `stop_at_failure`
    (TaskPlanner's): a case's plan ends at its first unsolved problem, whose columns say what failed;
    the later problems' columns are empty (False: every problem planned). Cases are independent
    (no warm start from another case), so a resumed sweep gives the rows an uninterrupted one does.
    """

    name = "ipopt"

    def __init__(self, preset="default", bounce="paper", collision="box", refine=True, screen="auto",
                 verify=True, robot="aros", start="ik", known_optimum=True, least_distance=True, sensitivity=None,
                 stop_at_failure=True):
        self._configure(robot, {}, sensitivity, preset=preset, bounce=bounce, collision=collision, refine=refine,
                        screen=screen, verify=verify, start=start, known_optimum=known_optimum,
                        least_distance=least_distance, stop_at_failure=stop_at_failure)

    def run(self, target: Target, cases, scope: str = "plan"):
        """Yield (index, row) for each (index, case) of `cases`, as each finishes."""
        from .verify import verify_plan

        o = self.opts
        for index, case in cases:
            start = time.perf_counter()
            solved = {}
            try:
                planner, sols = case_planner(self.robot, target, case, o), {}
                plan = planner.plan(sols)
                solved[index] = (planner, sols, split_case(target, case)[1])
                if o["verify"]:
                    plan = dataclasses.replace(plan, verification=verify_plan(self.robot, plan))
                row = plan_row(self.robot, plan, scope)
            except KeyboardInterrupt:
                raise
            except Exception as err:  # a failed case is a row, never a crash of the sweep
                row = {"status": "error", "error": f"{type(err).__name__}: {err}"}
            self._with_sensitivities({index: row}, solved)
            row["plan_time_s"] = time.perf_counter() - start
            yield index, row


def _guarded(gen):
    """A planner generator whose exception becomes its result (a lane fails alone)."""
    try:
        return (yield from gen)
    except KeyboardInterrupt:
        raise
    except Exception as err:
        return err


VERIFY_METHODS = ("jax", "trimesh")


class JaxBackend(_PlannerBackend):
    """Solves the cases of a sweep in lock-step batches with the pure-JAX IPM: `chunk` cases at a
    time, each round of their posed problems solved together (`strategies.solve_many`: one vmapped
    call per problem layout, so refined P#b of another sample count run as their own group).

    Verification at 10·N_t samples in JAX (`verify="jax"`: the model check and the exact sphere–box
    distances of `geometry`), or with trimesh per case (`verify="trimesh"`, the IPOPT backend's
    check), or none (False). A case that raises, or whose planner fails, is a row with its status, as
    in IpoptBackend (`stop_at_failure` as there; where a batched solve raises, the chunk's cases are
    planned again one at a time, so only a case that raises alone is an error row); a chunk's rows
    are yielded (and written) when the chunk finishes; each row's plan_time_s is its share of the
    chunk's wall time. Cases are independent of their chunk (no warm start between cases), so a
    resumed sweep gives the rows an uninterrupted one does, up to the batched arithmetic's roundoff.
    `sensitivity=[parameters]`: the derivative columns of `sensitivity_rows`, the solved lanes of a
    chunk differentiated in one vmapped call per layout.
    """

    name = "jax"

    def __init__(self, chunk=64, preset="default", bounce="paper", collision="box", refine=True, screen="auto",
                 verify="jax", robot="aros", start="ik", known_optimum=True, least_distance=True, sensitivity=None,
                 stop_at_failure=True):
        if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
            raise ValueError(f"chunk = {chunk!r}: expected an integer >= 1 (cases solved together)")
        if verify is not False and verify not in VERIFY_METHODS:
            raise ValueError(f"verify = {verify!r}: expected one of {list(VERIFY_METHODS)} or False")
        self._configure(robot, {"chunk": chunk, "verify": verify}, sensitivity, preset=preset, bounce=bounce,
                        collision=collision, refine=refine, screen=screen, start=start,
                        known_optimum=known_optimum, least_distance=least_distance, stop_at_failure=stop_at_failure)

    def _pose(self, target: Target, case: dict, index, planners: dict, solved: dict):
        """A new planner of the case in planners[index], and in solved[index] (the planner, the
        solutions it will record, the case's parameter overrides)."""
        planners[index] = case_planner(self.robot, target, case, self.opts, solver="ipm")
        solved[index] = (planners[index], {}, split_case(target, case)[1])

    @staticmethod
    def _drive(order, planners: dict, solved: dict) -> list:
        """The Plans (or exceptions) of the planners of `order`, their problems solved together."""
        from .strategies import solve_many
        from .tasks import drive_many, recording

        first = planners[order[0]]
        return drive_many([_guarded(recording(planners[i].steps(), solved[i][1])) for i in order],
                          lambda batch: solve_many(first.policy, first.solver, batch))

    def _alone(self, target: Target, case: dict, index, planners: dict, solved: dict):
        """The Plan of one case planned alone (a new planner, its own solver calls), or the exception
        that stopped it; planners[index] and solved[index] become the new run's."""
        try:
            self._pose(target, case, index, planners, solved)
            return self._drive([index], planners, solved)[0]
        except KeyboardInterrupt:
            raise
        except Exception as err:
            return err

    def run(self, target: Target, cases, scope: str = "plan"):
        """Yield (index, row) for each (index, case) of `cases`, a chunk at a time."""
        from .verify import verify_plan

        o = self.opts
        cases = list(cases)
        for a in range(0, len(cases), o["chunk"]):
            chunk = cases[a:a + o["chunk"]]
            start = time.perf_counter()
            rows, planners, solved = {}, {}, {}
            for index, case in chunk:
                try:
                    self._pose(target, case, index, planners, solved)
                except Exception as err:
                    rows[index] = {"status": "error", "error": f"{type(err).__name__}: {err}"}
            order = list(planners)
            if order:
                try:
                    plans = self._drive(order, planners, solved)
                except KeyboardInterrupt:
                    raise
                except Exception:  # a batched solve raised: each case again alone, so only those that raise fail
                    plans = [self._alone(target, dict(chunk)[i], i, planners, solved) for i in order]
                for index, plan in zip(order, plans):
                    try:
                        if isinstance(plan, Exception):
                            raise plan
                        if o["verify"]:
                            plan = dataclasses.replace(plan, verification=verify_plan(
                                self.robot, plan, distances=o["verify"]))
                        rows[index] = plan_row(self.robot, plan, scope)
                    except KeyboardInterrupt:
                        raise
                    except Exception as err:
                        rows[index] = {"status": "error", "error": f"{type(err).__name__}: {err}"}
                self._with_sensitivities(rows, solved)
            share = (time.perf_counter() - start) / len(chunk)
            for index, _ in chunk:
                rows[index]["plan_time_s"] = share
                yield index, rows[index]


BACKENDS = {"ipopt": IpoptBackend, "jax": JaxBackend}
SOLVER_BACKENDS = {"ipopt": "ipopt", "ipm": "jax"}
"""A sweep file's `[options] solver` names the backend: IPOPT one case at a time, or the IPM batched."""


# --------------------------------------------------------------------------- storage


def _cell(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


class SweepStore:
    """The on-disk table of a sweep: sweep.json (the spec), results.csv, results.parquet/part-*.parquet."""

    def __init__(self, path, spec: dict, cols: list, restart: bool = False):
        self.path = Path(path)
        self.spec, self.cols = spec, cols
        self.names = [c for c, _ in cols]
        self.csv = self.path / "results.csv"
        self.parquet = self.path / "results.parquet"
        spec_file = self.path / "sweep.json"
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ValueError(f"sweep output {self.path}: cannot create it ({err.strerror})") from None
        self._lock()
        try:
            self._open(spec_file, restart)
        except BaseException:
            self.close()
            raise

    def _open(self, spec_file: Path, restart: bool):
        if restart:
            for p in [spec_file, self.csv, *self.parquet.glob("part-*.parquet")]:
                p.unlink(missing_ok=True)
        if spec_file.exists():
            try:
                old = json.loads(spec_file.read_text())
            except (ValueError, UnicodeDecodeError) as err:
                raise SweepMismatch(f"{spec_file}: not a sweep spec ({err}); use another output "
                                    "directory or restart=True") from None
            for key in ("version", "target", "scope", "backend", "options", "cases"):
                if old.get(key) != self.spec.get(key):
                    raise SweepMismatch(
                        f"{self.path} holds a different sweep: its {key!r} is {old.get(key)!r}, this "
                        f"sweep's is {self.spec.get(key)!r}; use another output directory or restart=True")
        self.parquet.mkdir(exist_ok=True)
        self.staging = self.path / ".staging"  # parts are written here, then moved into the dataset
        self.staging.mkdir(exist_ok=True)
        for stale in [*self.staging.iterdir(), *self.parquet.glob("*.tmp")]:  # left by a kill
            stale.unlink()
        if not spec_file.exists():
            tmp = spec_file.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(self.spec, indent=1))
            os.replace(tmp, spec_file)
        self.done = self._read_done()

    def _lock(self):
        """Hold an exclusive lock on DIR/.lock while this store is open (released when the process
        ends, however it ends): a second sweep in the same directory is refused."""
        import fcntl

        self._lock_file = open(self.path / ".lock", "a")
        try:
            fcntl.flock(self._lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lock_file.close()
            raise SweepMismatch(f"{self.path}: another sweep is running in this directory") from None

    def close(self):
        """Release the directory's lock."""
        if not self._lock_file.closed:
            self._lock_file.close()

    def _parts(self) -> dict:
        return {int(p.stem.split("-")[1]): p for p in self.parquet.glob("part-*.parquet")}

    def _write_csv(self, lines: list):
        """Replace results.csv atomically by the header and `lines` (lists of cells)."""
        tmp = self.csv.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(self.names)
            w.writerows(lines)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.csv)

    def _read_done(self) -> set:
        """The finished cases: a line in results.csv *and* a Parquet part. A line cut by a crash, or
        a line whose part is missing, is dropped (the case runs again); an empty or missing
        results.csv is rebuilt from the parts."""
        import pyarrow.parquet as pq

        parts = self._parts()
        text = self.csv.read_text() if self.csv.exists() else ""
        if not text.strip():
            lines = []
            for case in sorted(parts):
                row = pq.read_table(parts[case], schema=self.schema).to_pylist()[0]
                lines.append([_cell(row.get(n)) for n in self.names])
            self._write_csv(lines)
            return set(parts)
        cut = not text.endswith("\n")  # a line cut by a crash: that case is not done
        if cut:
            text = text[:text.rfind("\n") + 1]
        rows = list(csv.reader(io.StringIO(text)))
        if not rows or rows[0] != self.names:
            raise SweepMismatch(f"{self.csv}: its header is not this sweep's columns")
        lines = [r for r in rows[1:] if r]
        kept = [r for r in lines if int(r[0]) in parts]
        if cut or len(kept) != len(lines):
            self._write_csv(kept)
        return {int(r[0]) for r in kept}

    @property
    def schema(self):
        """The Arrow schema of the table (column types fixed before the first case)."""
        import pyarrow as pa

        return pa.schema([(n, getattr(pa, t)()) for n, t in self.cols])

    def append(self, row: dict):
        """Write one finished case: its Parquet part (atomically), then its CSV line (flushed)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        unknown = set(row) - set(self.names)
        if unknown:
            raise KeyError(f"row of case {row.get('case')}: columns not in the sweep table: {sorted(unknown)}")
        table = pa.table({n: [row.get(n)] for n in self.names}, schema=self.schema)
        part = self.parquet / f"part-{row['case']:06d}.parquet"
        tmp = self.staging / part.name  # outside the dataset: a kill mid-write never breaks reading it
        pq.write_table(table, tmp)
        os.replace(tmp, part)
        with open(self.csv, "a", newline="") as f:
            csv.writer(f).writerow([_cell(row.get(n)) for n in self.names])
            f.flush()
            os.fsync(f.fileno())
        self.done.add(int(row["case"]))

    def frame(self):
        """The table of the finished cases as a pandas DataFrame (from the Parquet parts), by case."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        schema = self.schema
        tables = [pq.read_table(p, schema=schema) for p in sorted(self.parquet.glob("part-*.parquet"))
                  if int(p.stem.split("-")[1]) in self.done]
        if not tables:
            return schema.empty_table().to_pandas()
        return pa.concat_tables(tables).to_pandas().sort_values("case").reset_index(drop=True)


@dataclasses.dataclass
class SweepResult:
    """A finished (or interrupted) sweep: its directory, its table and how many cases ran now."""

    path: Path
    frame: object  # pandas.DataFrame, one row per finished case, sorted by case
    cases: int
    ran: int
    skipped: int

    @property
    def csv(self) -> Path:
        return self.path / "results.csv"

    @property
    def parquet(self) -> Path:
        return self.path / "results.parquet"


def _spec_hash(spec: dict) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]


def sweep(target, grid: dict | None = None, cases: list | None = None, out=None, backend=None,
          scope: str = "plan", progress: bool = True, restart: bool = False, max_cases: int | None = None,
          cluster=None, **backend_options) -> SweepResult:
    """Run a parameter sweep; rows are on disk as each case finishes, and a rerun resumes.

    target: "task2", "task1:m1" (first movement only), a scene path or a Scene.
    grid: {name: [values]} for a full grid, or cases: [{name: value}, ...] (exactly one of them).
    out: output directory (default out/sweeps/<target>-<hash of the spec>, so rerunning the same
    call resumes it). backend: "ipopt" (IpoptBackend(**backend_options), the default; also
    `solver="ipopt"`), "jax" (JaxBackend: the batched IPM; also `solver="ipm"`) or an object with
    name, options() and run(target, [(index, case)], scope) yielding (index, row). scope: metric segments,
    "plan" (each movement's P#b trajectory), "movement" or "task". max_cases: stop after running
    this many new cases (the rest resume later). Ctrl-C stops after writing the finished cases.
    cluster: run the cases on Dask workers (`cluster.ClusterBackend`): "local" / "local:N" (a
    LocalCluster of N worker processes on this machine), a scheduler address, or a
    distributed.Client; the table, its spec and resume are the same as without it.
    """
    t = parse_target(target)
    if (grid is None) == (cases is None):
        raise ValueError("sweep: give exactly one of grid (a full grid) or cases (a list of cases)")
    if scope not in SCOPES:
        raise ValueError(f"scope = {scope!r}: expected one of {SCOPES}")
    if max_cases is not None and (isinstance(max_cases, bool) or not isinstance(max_cases, int)
                                  or max_cases < 0):
        raise ValueError(f"max_cases = {max_cases!r}: expected an integer >= 0 (or None: every case)")
    case_list = check_cases(t, grid_cases(grid) if grid is not None else list(cases))
    if backend is None or isinstance(backend, str):
        solver = backend_options.pop("solver", None)
        if solver is not None and solver not in SOLVER_BACKENDS:
            raise ValueError(f"solver = {solver!r}: expected one of {sorted(SOLVER_BACKENDS)}")
        if backend is None:
            backend = SOLVER_BACKENDS[solver or "ipopt"]
        elif solver is not None and SOLVER_BACKENDS[solver] != backend:
            raise ValueError(f"solver = {solver!r} and backend = {backend!r} disagree: the {backend} backend "
                             f"solves with {[k for k, v in SOLVER_BACKENDS.items() if v == backend][0]!r}")
        if backend not in BACKENDS:
            raise ValueError(f"backend = {backend!r}: expected one of {sorted(BACKENDS)} or a backend object")
        cls = BACKENDS[backend]
        known = set(inspect.signature(cls).parameters)
        unknown = sorted(set(backend_options) - known)
        if unknown:
            raise ValueError(f"sweep: unknown options {unknown} of the {backend} backend; expected some of "
                             f"{sorted(known)}")
        backend = cls(**backend_options)
    elif backend_options:
        raise ValueError(f"sweep: options {sorted(backend_options)} go to the backend's constructor")
    if cluster is not None:
        from .cluster import ClusterBackend

        backend = ClusterBackend(backend, cluster, rebuild=type(backend) in BACKENDS.values())
    sens = backend.options().get("sensitivity") or []
    if sens and scope != "plan":
        raise ValueError(f"sensitivity = {sens}: derivatives are of the plan stage; expected scope 'plan', "
                         f"got {scope!r}")
    cols = columns(t, case_list, scope, sens)
    spec = {"version": SPEC_VERSION, "target": t.label, "scene_file": str(t.scene.path),
            "scope": scope, "backend": backend.name, "options": backend.options(), "cases": case_list}
    spec = json.loads(json.dumps(spec))  # the spec as it reads back from sweep.json
    default = Path("out") / "sweeps" / f"{t.label.replace(':', '-')}-{_spec_hash(spec)}"
    path = Path(out) if out is not None else default
    store = SweepStore(path, spec, cols, restart=restart)
    todo = [(i, c) for i, c in enumerate(case_list) if i not in store.done]
    skipped = len(case_list) - len(todo)
    if max_cases is not None:
        todo = todo[:max_cases]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(case_list), initial=skipped, unit="case", desc=t.label, dynamic_ncols=True)
    ran = 0
    try:
        for index, row in backend.run(t, todo, scope):
            full = {"case": index, **case_list[index], **row}
            store.append(full)
            ran += 1
            if bar is not None:
                bar.set_postfix_str(f"case {index}: {full['status']}")
                bar.update(1)
    except KeyboardInterrupt:
        print(f"\nsweep interrupted: {len(store.done)} of {len(case_list)} cases are in {path}; run "
              f"the same sweep again to resume", file=sys.stderr)
        raise
    finally:
        store.close()
        if bar is not None:
            bar.close()
    return SweepResult(path, store.frame(), len(case_list), ran, skipped)


def load_config(path) -> dict:
    """A sweep config (TOML): target, [grid] or [[cases]], optional out, scope and [options]."""
    import tomllib

    path = Path(path)
    if path.is_dir():
        raise ValueError(f"sweep config {path}: is a directory; expected a TOML file")
    try:
        cfg = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"sweep config {path}: no such file") from None
    except UnicodeDecodeError as err:
        raise ValueError(f"sweep config {path}: not UTF-8 text ({err.reason} at byte {err.start})") from None
    except OSError as err:
        raise ValueError(f"sweep config {path}: cannot be read ({err.strerror})") from None
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"sweep config {path}: not valid TOML ({err})") from None
    if "options" in cfg and not isinstance(cfg["options"], dict):
        raise ValueError(f"sweep config {path}: [options] must be a table, got {cfg['options']!r}")
    allowed = {"target", "grid", "cases", "out", "scope", "options"}
    unknown = set(cfg) - allowed
    if unknown:
        raise ValueError(f"sweep config {path}: unknown keys {sorted(unknown)}; expected {sorted(allowed)}")
    if "target" not in cfg:
        raise ValueError(f"sweep config {path}: missing 'target' (e.g. target = \"task1:m1\")")
    if ("grid" in cfg) == ("cases" in cfg):
        raise ValueError(f"sweep config {path}: give exactly one of [grid] or [[cases]]")
    return cfg
