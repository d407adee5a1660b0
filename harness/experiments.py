"""Every experiment, as a small spec over one runner.

An experiment's cells are env x method x training seed x tag; a tag is a named set of config
overrides (Table 3's loss sets, the closed-loop intervals). :func:`plan` resolves a spec into
cells and the stage jobs that build them (collect -> train -> eval or probe; jobs that build the
same artifact are merged, so the dataset of all tags, or the model that every h evaluates, is
built once), :func:`run` runs them and writes the results folder::

    <runs>/results/<experiment>-<preset>[-<hash of non-default choices>]/
        episodes.parquet (probes.parquet)   the cells' rows, with columns ``cell`` and ``tag``
        strips/<cell>.png                   the episode (or decoding) strip of each cell
        strips/<cell>-failures.png          an evaluation cell's typical failures (start, end,
                                            goal), where it has failures
        meta.json                           the contract the report reads (``reports.schema``)

``meta.json`` follows ``reports.schema.ResultsMeta``: ``schema_version``, the experiment,
preset, envs, methods, seeds, tags and overrides, the protocol fields, the resolved config of
every cell (by cell id), the strip paths (relative to the results folder), the datasets, the
failures and the wall time. The rows have at least ``reports.schema.ROW_COLUMNS`` of their
stage.

To add an experiment, add an :class:`Experiment` to :data:`EXPERIMENTS`; to add a method, add it
to ``models.methods`` (the experiments pick up every learned method by default).
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from envs import BUILTIN_ENVS, env_name
from envs.dataset import MANIFEST
from envs.files import ArtifactError, read_json, sha256_file, write_json, write_parquet
from envs.libero_venv import unavailable_reason
from envs.plugins import FAILED
from envs.provenance import provenance_for
from harness.config import (
    EXTERNAL,
    LIBERO_ENV,
    AnyConfig,
    Config,
    ConfigError,
    LiberoConfig,
    apply_overrides,
    make_config,
    to_dict,
)
from harness.rows import read_rows, recorded
from harness.runs import dataset_dir, model_dir, suffixed
from harness.scheduler import Job, cell_jobs, merge, run_jobs
from harness.stages import is_done
from models.methods import (
    BUILTIN_METHODS,
    LIBERO_METHODS,
    LIBERO_REFERENCES,
    REFERENCES,
    learned,
    plugin_methods,
)
from reports.schema import results_meta

LOSS_SETS: dict[str, tuple[bool, bool, bool]] = {
    "int": (True, False, False),
    "enc+consist": (False, True, True),
    "int+enc": (True, True, False),
    "int+consist": (True, False, True),
    "all": (True, True, True),
}
"""Table 3's loss sets: name -> (L_int, L_enc, L_consist) switched on (``all`` is the default)."""

H_VALUES: tuple[int, ...] = (5, 10, 15, 20, 25)
"""The paper's closed-loop intervals h (env steps between two replans)."""

NOT_COMPARABLE = ("scripted demonstrations, reduced evaluation: not comparable to the "
                  "published numbers")
"""The label of every Table 2 produced here while the data are scripted (not LIBERO's human
demonstrations) and the evaluation is reduced."""


def libero_unavailable() -> str:
    """Why Table 2 cannot run here ("" when LIBERO's worker runs)."""
    why = unavailable_reason()
    return f"LIBERO is not available: {why}" if why else ""

SCALING_STEPS: tuple[int, ...] = (400, 800, 1600, 3200)
"""Training budgets (``train.max_steps``) of the scaling experiment."""

STATE_SCALING_STEPS: tuple[int, ...] = (1250, 5000, 20000)
"""Its budgets on the state track (``model.encoder=mlp``): a quarter of, the same as and four
times the state preset's 5,000 steps (a pixel budget of 3,200 is below what a state model
trains)."""

SCALING_EPISODES: tuple[int, ...] = (500, 2000, 10000)
"""Dataset sizes (``data.episodes``) of the data-scaling experiment (the state track)."""

ABLATION_SEED = 3072
"""The paper's training seed for every ablation (Table 3, closed-loop interval, probes)."""


def loss_set_overrides(name: str) -> tuple[str, ...]:
    """The ``rwm.loss_*`` overrides of a Table 3 loss set."""
    flags = LOSS_SETS[name]
    return tuple(f"rwm.loss_{term}={str(on).lower()}"
                 for term, on in zip(("int", "enc", "consist"), flags))


def override_key(override: str) -> str:
    """The config key of a ``--set`` override (``plan.h`` of ``plan.h=7``)."""
    return override.split("=", 1)[0].strip()


# --- which training seeds an experiment runs -------------------------------------------------------
REFERENCE_SEED = 0
"""The training seed in the folder name and rows of every reference row (floors, ceiling): they
train nothing and draw their episodes from the eval seeds alone, so one evaluation serves every
training seed, including a later command that runs only other seeds (``--set
eval.train_seeds=42``), which evaluated them again under ``s42`` before."""

SeedRule = Callable[[Config, bool], list[int]]
"""(config, whether the user set eval.train_seeds) -> the training seeds of the cells."""


def all_train_seeds(cfg: Config, explicit: bool) -> list[int]:
    return list(cfg.eval.train_seeds)


def ablation_seeds(cfg: Config, explicit: bool) -> list[int]:
    """The paper's ablation seed 3072, unless the user sets ``eval.train_seeds``."""
    return list(cfg.eval.train_seeds) if explicit else [ABLATION_SEED]


def reused_seed(cfg: Config, explicit: bool) -> list[int]:
    """3072 where the preset trains it (paper), else the preset's first training seed, so the
    probes reuse Table 1's models; the user's ``eval.train_seeds`` if set."""
    ts = list(cfg.eval.train_seeds)
    return ts if explicit else [ABLATION_SEED if ABLATION_SEED in ts else ts[0]]


@dataclass(frozen=True)
class Experiment:
    """The cells of an experiment: env x method x training seed x tag."""

    name: str
    description: str
    stage: str = "eval"
    """The last stage of every cell: ``eval`` (rows in episodes.parquet) or ``probe``."""
    methods: tuple[str, ...] = BUILTIN_METHODS
    """Its learned methods (default: every built-in method of ``models.methods``; a plug-in's
    method runs when ``--method`` names it)."""
    references: bool = False
    """Also evaluate the reference rows (random, noop) once per env and tag."""
    envs: tuple[str, ...] = BUILTIN_ENVS
    """Its envs when ``--env`` is not given (a plug-in's env runs when ``--env`` names it)."""
    tags: dict[str, tuple[str, ...]] = field(default_factory=lambda: {"": ()})
    """Tag -> the config overrides of its cells ("" : none)."""
    state_tags: dict[str, tuple[str, ...]] | None = None
    """Its tags on the state track (``model.encoder=mlp``) where they differ (``tags`` if None)."""
    seeds: SeedRule = all_train_seeds
    table: str = "tagged"
    """The table the report draws from its rows (``reports.schema.TABLE_KINDS``)."""

    def tags_for(self, cfg: AnyConfig) -> dict[str, tuple[str, ...]]:
        """Its tags for cells whose base config is ``cfg``: ``state_tags`` on the state track
        (``model.encoder=mlp``) where it has them, else ``tags``."""
        if self.state_tags is not None and cfg.model.encoder == "mlp":
            return self.state_tags
        return self.tags

    @property
    def varied_keys(self) -> list[str]:
        """The config keys its tags set (``plan.h`` for the closed-loop interval)."""
        tags = [*self.tags.values(), *(self.state_tags or {}).values()]
        return sorted({override_key(o) for extra in tags for o in extra})
    state_only: bool = False
    """Only on the state track (``model.encoder=mlp``): its datasets are too large to render."""
    reference_rows: tuple[str, ...] = REFERENCES
    """Its untrained rows (with ``references``): the floors, and for Table 2 its ceiling."""
    protocol: dict[str, str] = field(default_factory=dict)
    """Protocol facts in words, beside the protocol fields of its cells (``meta.json``)."""
    comparability: str | None = None
    """Why its rows are not comparable to the published ones, when they are not."""
    unavailable: Callable[[], str] | None = None
    """Why it cannot run on this machine ("" when it can), checked before any job starts."""

    @property
    def rows_file(self) -> str:
        return "probes.parquet" if self.stage == "probe" else "episodes.parquet"


EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in (
    Experiment("table1", "Table 1: every method on every env, with the random and no-op floors",
               references=True, table="table1"),
    Experiment("table3", "Table 3: RWM trained with each loss set (PushT), beside the state "
               "oracle trained with the same loss set", methods=("rwm", "oracle"),
               envs=("pusht",), tags={n: loss_set_overrides(n) for n in LOSS_SETS},
               seeds=ablation_seeds, table="table3"),
    Experiment("closeloop", "Closed-loop interval: one RWM per env evaluated at each h",
               methods=("rwm",), tags={f"h{h}": (f"plan.h={h}",) for h in H_VALUES},
               seeds=ablation_seeds, table="closeloop"),
    Experiment("probes", "Frozen-encoder state and action probes of RWM and LeWM",
               stage="probe", methods=("rwm", "lewm"), seeds=reused_seed, table="probes"),
    Experiment("scaling", "Does compute close the gap? RWM and the state oracle trained at "
               "several budgets on the same data", methods=("rwm", "oracle"),
               envs=("pusht", "reacher"),
               tags={f"steps{n}": (f"train.max_steps={n}",) for n in SCALING_STEPS},
               state_tags={f"steps{n}": (f"train.max_steps={n}",) for n in STATE_SCALING_STEPS},
               table="scaling"),
    Experiment("table2", "Table 2: LIBERO-Goal per-task SR of RWM (delta predictor, proprio "
               "fusion, task conditioning) and a behaviour-cloning reference, between the "
               "random and no-op floors and the scripted expert's ceiling",
               methods=tuple(LIBERO_METHODS), references=True, envs=(LIBERO_ENV,),
               reference_rows=LIBERO_REFERENCES, table="table2",
               protocol={"success": "LIBERO's checker of the task's BDDL goal, any step"},
               comparability=NOT_COMPARABLE, unavailable=libero_unavailable),
    Experiment("scaling_data", "Does data close the gap? RWM and the state oracle trained with "
               "the same step budget on 500, 2,000 and 10,000 episodes (the state track: "
               "render-free data)", methods=("rwm", "oracle"), envs=("pusht", "tworoom"),
               tags={f"episodes{n}": (f"data.episodes={n}",) for n in SCALING_EPISODES},
               table="scaling", state_only=True),
)}
"""``harness run NAME`` runs ``EXPERIMENTS[NAME]``."""

PROTOCOL_FIELDS = {
    "eval": ("eval.goal_offset", "eval.budget", "eval.episodes", "eval.eval_seeds",
             "eval.start_split", "plan.h", "plan.horizon"),
    "probe": ("probe.epochs", "probe.hidden", "probe.lr", "probe.batch_size", "probe.val_frac"),
    "libero": ("eval.episodes", "eval.max_steps", "eval.wait_steps", "eval.h",
               "eval.eval_seeds", "eval.tasks", "data.init_split"),
}
"""The protocol fields of a results folder's ``meta.json``, by the experiment's last stage
(LIBERO-Goal's own)."""


def experiment(name: str) -> Experiment:
    if name not in EXPERIMENTS:
        raise ConfigError(f"unknown experiment {name!r}; choose from {', '.join(EXPERIMENTS)}")
    return EXPERIMENTS[name]


@dataclass(frozen=True)
class Cell:
    id: str
    env: str
    method: str
    seed: int
    tag: str
    cfg: AnyConfig
    folder: Path
    """Its final artifact (an eval or a probe folder)."""


@dataclass(frozen=True)
class Plan:
    """An experiment resolved for one preset, envs, methods and overrides."""

    spec: Experiment
    preset: str
    envs: list[str]
    methods: list[str]
    seeds: list[int]
    overrides: list[str]
    cells: list[Cell]
    jobs: list[Job]
    out: Path
    """The results folder."""
    tags: dict[str, tuple[str, ...]]
    """Its tags as resolved: the experiment's, or its ``state_tags`` on the state track."""


def _env(name: str, spec: Experiment) -> str:
    """An env's short name: a goal-image env's, or LIBERO-Goal for the experiment made of it."""
    if spec.envs == (LIBERO_ENV,) or name == LIBERO_ENV:
        if name != LIBERO_ENV or spec.envs != (LIBERO_ENV,):
            raise ValueError(f"{spec.name} runs on {', '.join(spec.envs)}, not {name}")
        return name
    return env_name(name)


def _get(cfg: AnyConfig, key: str):
    section, name = key.split(".", 1)
    return getattr(getattr(cfg, section), name)


def plan(name: str, *, preset: str, runs: Path, envs: list[str] | None = None,
         methods: list[str] | None = None, references: bool | None = None,
         overrides: list[str] | tuple[str, ...] = ()) -> Plan:
    """Resolve experiment ``name`` into cells, jobs and its results folder. ``envs``/``methods``
    default to the experiment's, ``references`` to whether it has the reference rows."""
    spec = experiment(name)
    runs, overrides = Path(runs), list(overrides or ())
    try:
        env_list = [_env(e, spec) for e in (envs or spec.envs)]
    except ValueError as e:
        raise ConfigError(str(e)) from None
    method_list = list(methods or spec.methods)
    refs = spec.references if references is None else references
    valid = spec.methods + (spec.reference_rows if spec.stage == "eval" else ())
    if spec.envs != (LIBERO_ENV,):  # a plug-in's method joins any goal-image experiment
        valid += tuple(m for m in plugin_methods() if m not in valid)
        if spec.stage == "eval":  # an outside policy (harness eval --policy)
            valid += (EXTERNAL,)
    for m in method_list:
        if m in FAILED:  # a plug-in that did not load: its own line
            raise ConfigError(FAILED[m])
        if m not in valid:
            raise ConfigError(f"unknown method {m!r} for {name}; choose from {', '.join(valid)}")
    rows = [m for m in method_list if learned(m)] + [m for m in method_list if not learned(m)]
    rows += [m for m in spec.reference_rows if refs and m not in rows]
    given = {override_key(o) for o in overrides}
    explicit = "eval.train_seeds" in given
    cfgs, tags = {}, spec.tags
    for e in env_list:
        base = apply_overrides(make_config(preset, e), overrides)
        tags = spec.tags_for(base)
        for tag, extra in tags.items():
            cfgs[(e, tag)] = apply_overrides(base, list(extra))
    clash = sorted(set(spec.varied_keys) & given)
    if clash:  # the tags would set it again, while meta.json recorded the user's value
        raise ConfigError(f"--set {', '.join(clash)}: {name} sets it itself in each of its cells "
                          f"({', '.join(t for t in tags if t)}); run another experiment "
                          f"(table1) with that value")
    if spec.state_only and any(c.model.encoder != "mlp" for c in cfgs.values()):
        raise ConfigError(f"{name} collects up to {max(SCALING_EPISODES)} episodes per env: run "
                          "it on the state track (--preset state, or --set model.encoder=mlp "
                          "--set data.render=false)")
    seeds = spec.seeds(next(iter(cfgs.values())), explicit)
    cells, jobs = [], []
    for (e, tag), cfg in cfgs.items():
        for m in rows:
            for s in (seeds if learned(m) else (REFERENCE_SEED,)):
                cj = cell_jobs(cfg, m, s, runs, spec.stage)
                cid = f"{e}-{m}-s{s}" + (f"-{tag}" if tag else "")
                cells.append(Cell(cid, e, m, s, tag, cfg, cj[-1].folder))
                jobs += cj
    choices = {}
    if env_list != [_env(e, spec) for e in spec.envs]:
        choices["envs"] = env_list
    if rows != list(spec.methods) + (list(spec.reference_rows) if spec.references else []):
        choices["methods"] = rows
    if overrides:
        choices["overrides"] = overrides
    out = runs / "results" / suffixed(f"{name}-{preset}", choices)
    return Plan(spec, preset, env_list, rows, seeds, overrides, cells, merge(jobs), out, tags)


def _protocol(p: Plan) -> dict:
    """Each protocol field's value, or the list of its values where the cells differ."""
    out = {}
    libero = isinstance(p.cells[0].cfg, LiberoConfig) if p.cells else False
    for key in PROTOCOL_FIELDS["libero" if libero else p.spec.stage]:
        vals = []
        for c in p.cells:
            v = _get(c.cfg, key)
            v = list(v) if isinstance(v, tuple) else v
            if v not in vals:
                vals.append(v)
        out[key] = vals[0] if len(vals) == 1 else vals
    out["train_seeds"] = p.seeds
    if p.spec.stage == "eval":
        out["success"] = "any step within the budget"
    if libero:
        split = out["data.init_split"]
        out["init_states"] = (f"LIBERO's init states {split}..49 (the demonstrations start "
                              "from the others)")
    return {**out, **p.spec.protocol}


def _dataset_facts(folder: Path, cfg: AnyConfig) -> dict:
    """What the report shows about a dataset: its size, policy and provenance block, the
    latter for the evaluation's ``goal_offset`` (object motion and already-solved starts);
    LIBERO-Goal's: the scripted demonstrations' success per task."""
    m = read_json(folder / MANIFEST, {}) or {}
    keep = ("env", "policy", "episodes", "episode_steps", "env_steps", "resolution",
            "render_every", "env_kwargs", "collect_wall_s", "content_hash")
    out = {k: m[k] for k in keep if k in m}
    if isinstance(cfg, LiberoConfig):
        out.update({k: m[k] for k in ("provenance", "demo_success") if k in m})
    elif "provenance" in m:
        out["provenance"] = provenance_for(folder, cfg.eval.goal_offset, m)
    return out


def _model_facts(folder: Path, runs: Path) -> dict:
    """The trained model's folder, steps, wall time and final validation metrics."""
    s = read_json(folder / "summary.json", {}) or {}
    out = {"folder": str(folder.relative_to(runs))}
    out.update({k: v for k, v in s.items() if k in ("steps", "wall_s") or k.startswith("val/")})
    return out


def run(p: Plan, runs: Path, workers: int = 2, cluster=None) -> Path:
    """Run a plan's jobs (``workers`` processes; 0: in this process; or as submitit jobs with
    ``cluster``, a ``harness.cluster.ClusterOptions``), then gather the cells' rows and strips
    into the results folder and write its ``meta.json``; return the folder."""
    import pandas as pd

    why = p.spec.unavailable() if p.spec.unavailable else ""
    if why:
        raise ConfigError(why)
    for path in (p.out.parent, p.out):  # where the results go: checked before any job runs
        if path.exists() and not path.is_dir():
            raise ArtifactError(f"{path} is a file where a results folder belongs; move it "
                                "away and run the same command again")
    t0 = time.perf_counter()
    title = f"{p.spec.name} ({p.preset})"
    ex = None
    if cluster is not None:
        from harness.cluster import Submitit

        ex = Submitit(cluster)
    failures = run_jobs(p.jobs, runs, workers, title, executor=ex)
    tag_keys = p.spec.varied_keys
    p.out.mkdir(parents=True, exist_ok=True)
    frames, cells, datasets = [], {}, {}
    for c in p.cells:
        data = dataset_dir(c.cfg, runs)
        entry = {"env": c.env, "method": c.method, "seed": c.seed, "tag": c.tag,
                 "artifact": str(c.folder.relative_to(runs)), "strip": None,
                 "dataset": str(data.relative_to(runs)), "config": to_dict(c.cfg)}
        if entry["dataset"] not in datasets:
            datasets[entry["dataset"]] = _dataset_facts(data, c.cfg)
        if learned(c.method):  # the trained model's validation metrics (scaling curves)
            entry["model"] = _model_facts(model_dir(c.cfg, c.method, c.seed, runs), runs)
        if is_done(p.spec.stage, c.folder):  # checked against its checksum: one line if not
            df = read_rows(p.spec.stage, c.folder)
            df["cell"], df["tag"] = c.id, c.tag
            for key in tag_keys:  # the setting each tag varies, as a column (loss_int, h, ...)
                df[key.split(".", 1)[1]] = _get(c.cfg, key)
            frames.append(df)
        done = is_done(p.spec.stage, c.folder)
        if done:  # the config the cell ran with, as its stage recorded it
            recorded(c.folder, "config.json")
        strip = done and recorded(c.folder, "decode.png" if p.spec.stage == "probe"
                               else "strip.png")  # checked against its checksum
        if strip:
            entry["strip"] = f"strips/{c.id}.png"
            (p.out / "strips").mkdir(exist_ok=True)
            shutil.copyfile(strip, p.out / entry["strip"])
        fails = done and p.spec.stage == "eval" and recorded(c.folder, "failures.png")
        if fails:  # typical failures: start, end, goal
            entry["failure_strip"] = f"strips/{c.id}-failures.png"
            (p.out / "strips").mkdir(exist_ok=True)
            shutil.copyfile(fails, p.out / entry["failure_strip"])
        cells[c.id] = entry
    full = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    checksums = {p.spec.rows_file: write_parquet(full, p.out / p.spec.rows_file)}
    for entry in cells.values():  # the strips the report embeds
        for key in ("strip", "failure_strip"):
            if entry.get(key):
                checksums[entry[key]] = sha256_file(p.out / entry[key])
    write_json(p.out / "meta.json", results_meta(
        experiment=p.spec.name, description=p.spec.description, table=p.spec.table,
        preset=p.preset,
        stage=p.spec.stage, rows=p.spec.rows_file, envs=p.envs, methods=p.methods,
        seeds=p.seeds, tags={t: list(o) for t, o in p.tags.items()},
        overrides=p.overrides, protocol=_protocol(p), cells=cells, datasets=datasets,
        comparability=p.spec.comparability, checksums=checksums,
        demo_success=[f for d in datasets.values() for f in d.get("demo_success", [])],
        failures=failures, wall_s=round(time.perf_counter() - t0, 1),
        created=time.strftime("%Y-%m-%dT%H:%M:%S")))
    return p.out
