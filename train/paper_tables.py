"""The paper's Tables 1-3 and Fig. 3 (shared/paper/AT-VLA.tex, Sec. 3-4) as specs: which model each row trains, how
it is evaluated, which rows are compared, and the paper's numbers (transcribed; None where the paper prints "-").

A row is a model (`Model`: trained once per training seed) evaluated under a `Condition` (start, touch at inference,
sensor noise). Rows of different tables that share a model and a condition share their evaluated cells.
"""
from __future__ import annotations

import dataclasses

from atvla_jax.config import BASELINES, VARIANTS

CONTACT_TASKS = ("unzip_bag", "stamp", "wipe_vase", "unscrew_lid")  # Table 1 and 3 (Table 3's column order)
MODALITY_TASKS = ("pick_place", "open_drawer", "stamp")  # Table 2
SENSOR_NOISE = 0.5  # N: std of the Gaussian noise of Table 2's noise row (= the contact label's threshold)


@dataclasses.dataclass(frozen=True)
class Model:
    """What is trained: `finetune` = `train.main finetune --variant V` from the pretrained vanilla VLA on the demos of
    every task; `baseline` = `train.contact_phase.train_baseline` (VTLA, RDP) on the contact phase of Table 1's tasks."""

    kind: str
    variant: str
    sets: tuple[str, ...] = ()  # model-config overrides of the fine-tune (`train.main --set`), beyond the paper
    tag: str = ""  # names a model with `sets` apart from the plain variant (its folder and cells)

    def __post_init__(self):
        if bool(self.sets) != bool(self.tag):
            raise ValueError(f"Model {self.kind} {self.variant}: `sets` {self.sets} and `tag` {self.tag!r} go together")

    @property
    def name(self) -> str:
        return f"{self.kind}_{self.variant}" + (f"_{self.tag}" if self.tag else "")


@dataclasses.dataclass(frozen=True)
class Condition:
    """How a model is evaluated: `start` "home" (the task's reset) or "grasped" (`contact_phase.GraspedStart`),
    `touch` at inference ("with", "zeros", "dropout"; "none" for a model without touch), `sensor_noise` in N."""

    start: str = "home"
    touch: str = "with"
    sensor_noise: float = 0.0


@dataclasses.dataclass(frozen=True)
class Row:
    key: str
    label: str
    model: Model | None  # None: a row of the paper only (pi0.5: no stand-in in simulation)
    condition: Condition = Condition()
    paper: str | None = None  # the key of the paper's numbers of this row
    headline: bool = False  # trained with every seed of `--seeds` (else the first only)

    def seeds(self, seeds) -> list[int]:
        """The training seeds this row is planned on, of the run's `seeds`: all for a headline row, else the first."""
        return list(seeds) if self.headline else list(seeds[:1])


@dataclasses.dataclass(frozen=True)
class Table:
    name: str
    title: str
    tasks: tuple[str, ...]
    columns: str  # "stages": every sub-stage of each task (Table 1); "overall": the last sub-stage + the average
    rows: tuple[Row, ...]
    comparisons: tuple[tuple[str, str], ...]  # (row A, row B): A - B, paired on the same episodes
    paper: dict  # {paper row: {task: [rate per sub-stage]} ("stages") or {task: rate, "avg": rate} ("overall")}


def _finetune(variant: str) -> Model:
    return Model("finetune", variant)


def _keep_state(variant: str) -> Model:
    """A gated variant with the state token kept beside the tactile one as the active query in contact (not the
    paper's switch): on the default run it kept all of the pretrained skill where the switch lost some
    (docs/results.md)."""
    return Model("finetune", variant, ("keep_state_in_contact=true",), "keep_state")


EX3_KEEP_STATE = _keep_state("Ex3")


VANILLA = Condition(touch="none")
GRASPED = Condition(start="grasped")

TABLE1 = Table(
    name="table1", title="Table 1: contact-rich tasks, every sub-stage", tasks=CONTACT_TASKS, columns="stages",
    rows=(
        Row("Ex0", "vanilla VLA, Ex0 (paper: GO-1)", _finetune("Ex0"), VANILLA, "GO-1", headline=True),
        Row("pi0.5", "pi0.5 (paper only)", None, paper="pi0.5"),
        Row("Ex3", "AT-VLA, Ex3", _finetune("Ex3"), Condition(), "AT-VLA", headline=True),
        Row("VTLA", "VTLA-like (contact phase, grasped start)", Model("baseline", "VTLA"), GRASPED, "VTLA",
            headline=True),
        Row("RDP", "RDP-like (contact phase, grasped start)", Model("baseline", "RDP"), GRASPED, "RDP", headline=True),
        Row("Ex0@grasped", "vanilla VLA, grasped start (beyond the paper)", _finetune("Ex0"),
            Condition(start="grasped", touch="none"), headline=True),
        Row("Ex3@grasped", "AT-VLA, grasped start (beyond the paper)", _finetune("Ex3"), GRASPED, headline=True),
        Row("Ex3+state", "AT-VLA, state token kept in contact (beyond the paper)", EX3_KEEP_STATE, Condition(),
            headline=True),
        # in a grasped start the pads touch from the first step, so the gate fires at once: these three rows tell the
        # query switch (the state token dropped) from the touch input and from the weights
        Row("Ex3+state@grasped", "AT-VLA, state token kept in contact, grasped start (beyond the paper)",
            EX3_KEEP_STATE, GRASPED, headline=True),
        Row("Ex3-zeros@grasped", "AT-VLA, touch zeroed, grasped start (beyond the paper)", _finetune("Ex3"),
            Condition(start="grasped", touch="zeros"), headline=True),
        Row("Ex3+state-zeros@grasped", "AT-VLA, state token kept, touch zeroed, grasped start (beyond the paper)",
            EX3_KEEP_STATE, Condition(start="grasped", touch="zeros"), headline=True),
    ),
    comparisons=(("Ex3", "Ex0"), ("Ex3+state", "Ex0"), ("Ex3+state", "Ex3"), ("Ex3", "VTLA"), ("Ex3", "RDP"),
                 ("Ex3@grasped", "VTLA"), ("Ex3@grasped", "RDP"),
                 ("Ex3@grasped", "Ex0@grasped"), ("Ex3+state@grasped", "Ex3@grasped"),
                 ("Ex3-zeros@grasped", "Ex3@grasped"), ("Ex3+state@grasped", "Ex0@grasped"),
                 ("Ex3+state@grasped", "Ex3+state-zeros@grasped"), ("Ex3+state@grasped", "VTLA"),
                 ("Ex3+state@grasped", "RDP")),
    paper={  # Table 1 of the paper; its stamp columns are Right Grasp -> Stamp -> Place
        "GO-1": {"unzip_bag": [1.0, 0.87, 0.87, 0.20], "stamp": [1.0, 0.80, 0.13],
                 "wipe_vase": [1.0, 0.93, 0.30, 0.07], "unscrew_lid": [1.0, 0.87, 0.27]},
        "pi0.5": {"unzip_bag": [1.0, 0.67, 0.67, 0.0], "stamp": [1.0, 0.53, 0.20],
                  "wipe_vase": [1.0, 0.73, 0.40, 0.33], "unscrew_lid": [0.93, 0.80, 0.46]},
        "AT-VLA": {"unzip_bag": [1.0, 0.80, 0.80, 0.33], "stamp": [0.90, 0.87, 0.46],
                   "wipe_vase": [1.0, 0.80, 0.80, 0.67], "unscrew_lid": [0.90, 0.87, 0.53]},
        "VTLA": {"unzip_bag": [None, None, 0.20, 0.00], "stamp": [None, 0.93, 0.13],
                 "wipe_vase": [None, None, 0.93, 0.60], "unscrew_lid": [None, None, 0.80]},
        "RDP": {"unzip_bag": [None, None, 0.87, 0.06], "stamp": [None, 0.40, 0.40],
                "wipe_vase": [None, None, 0.80, 0.33], "unscrew_lid": [None, None, 0.87]},
    },
)

TABLE2 = Table(
    name="table2", title="Table 2: modality-agnostic evaluation (the same Ex3 weights with and without touch)",
    tasks=MODALITY_TASKS, columns="overall",
    rows=(
        Row("Ex0", "vanilla VLA, Ex0 (paper: GO-1)", _finetune("Ex0"), VANILLA, "GO-1", headline=True),
        Row("pi0.5", "pi0.5 (paper only)", None, paper="pi0.5"),
        Row("Ex3-zeros", "AT-VLA w/o touch (zeroed at inference)", _finetune("Ex3"), Condition(touch="zeros"),
            "AT-VLA w/o", headline=True),
        Row("Ex3", "AT-VLA w/ touch (upper bound)", _finetune("Ex3"), Condition(), "AT-VLA w/", headline=True),
        Row("Ex3-dropout", "AT-VLA, touch lost with p = 0.5 per step (beyond the paper)", _finetune("Ex3"),
            Condition(touch="dropout")),
        Row("Ex3-noise", f"AT-VLA, sensor noise {SENSOR_NOISE:g} N (beyond the paper)", _finetune("Ex3"),
            Condition(sensor_noise=SENSOR_NOISE)),
        Row("Ex3+state", "AT-VLA, state token kept in contact (beyond the paper)", EX3_KEEP_STATE, Condition()),
    ),
    comparisons=(("Ex3-zeros", "Ex0"), ("Ex3", "Ex3-zeros"), ("Ex3-dropout", "Ex3"), ("Ex3-noise", "Ex3"),
                 ("Ex3+state", "Ex3")),
    paper={
        "GO-1": {"pick_place": 1.0, "open_drawer": 0.93, "stamp": 0.13, "avg": 0.68},
        "pi0.5": {"pick_place": 1.0, "open_drawer": 0.93, "stamp": 0.20, "avg": 0.70},
        "AT-VLA w/o": {"pick_place": 1.0, "open_drawer": 0.93, "stamp": 0.20, "avg": 0.70},
        "AT-VLA w/": {"pick_place": 1.0, "open_drawer": 0.93, "stamp": 0.46, "avg": 0.79},
    },
)


def _ablation_row(name: str) -> Row:
    v = VARIANTS[name]
    what = {"none": "no touch", "direct": "direct incorporation", "gated": "gate + adaptive cross-attention"}[
        v.tactile_mode]
    fmt = "" if v.tactile_mode == "none" else f", {v.tactile_format}"
    dual = ", reaction dual-stream" if v.dual_stream else ""
    return Row(name, f"{name}: {what}{dual}{fmt}", _finetune(name), VANILLA if v.tactile_mode == "none" else Condition(),
               name, headline=True)


# Every row of Table 3 (the paper's Ex0-Ex7 and our three rows that keep the state token in contact) is a headline
# row: trained with every seed of `--seeds`.
TABLE3 = Table(
    name="table3", title="Table 3: ablation (components x tactile format), overall success", tasks=CONTACT_TASKS,
    columns="overall",
    rows=tuple(_ablation_row(v) for v in VARIANTS) + tuple(  # the gated rows without the query switch
        Row(f"{v}+state", f"{v}: gate + adaptive cross-attention, {VARIANTS[v].tactile_format}, state token kept in "
            "contact (beyond the paper)", _keep_state(v), Condition(), headline=True)
        for v in ("Ex3", "Ex5", "Ex7")),
    comparisons=(("Ex1", "Ex0"), ("Ex2", "Ex0"), ("Ex3", "Ex2"), ("Ex3", "Ex0"), ("Ex5", "Ex4"), ("Ex7", "Ex6"),
                 ("Ex3", "Ex5"), ("Ex5", "Ex7"), ("Ex3+state", "Ex0"), ("Ex5+state", "Ex4"), ("Ex7+state", "Ex6"),
                 ("Ex5+state", "Ex5"), ("Ex7+state", "Ex7")),
    paper={name: dict(zip((*CONTACT_TASKS, "avg"), values)) for name, values in {
        "Ex0": (0.20, 0.33, 0.07, 0.27, 0.22), "Ex1": (0.07, 0.13, 0.07, 0.20, 0.13),
        "Ex2": (0.27, 0.40, 0.53, 0.33, 0.39), "Ex3": (0.33, 0.46, 0.67, 0.53, 0.50),
        "Ex4": (0.00, 0.13, 0.07, 0.00, 0.05), "Ex5": (0.27, 0.33, 0.27, 0.40, 0.32),
        "Ex6": (0.00, 0.00, 0.07, 0.00, 0.02), "Ex7": (0.27, 0.46, 0.47, 0.40, 0.40)}.items()},
)

TABLES = {t.name: t for t in (TABLE1, TABLE2, TABLE3)}

# Fig. 3: the paper contrasts fine-tuning without touch (Ex0) with direct tactile incorporation (Ex1); Ex3 adds the
# gate, read with either query. Frames: scripted episodes of these tasks.
# Beyond the paper: the state-kept Ex3 (Table 1's Ex3+state, the row that adds unzip_bag's contact skill), whose query
# in contact is z_T + z_S. {label in the figure: model}
FIG3_MODELS = {"Ex0": _finetune("Ex0"), "Ex1": _finetune("Ex1"), "Ex3": _finetune("Ex3"),
               "Ex3+state": EX3_KEEP_STATE}
FIG3_TASKS = CONTACT_TASKS
FIG3_COMPARISONS = (  # ((label, query), (label, query)): target share A - B on the same frames
    (("Ex1", "tactile"), ("Ex0", "state")), (("Ex3", "gate"), ("Ex0", "state")), (("Ex3", "tactile"), ("Ex3", "state")),
    (("Ex3+state", "gate"), ("Ex0", "state")), (("Ex3+state", "tactile"), ("Ex3+state", "state")))

# Where the paper disagrees with itself: kept next to the numbers so that nobody "fixes" the transcription.
PAPER_NOTES = {
    "table3": "The paper's Ex0 stamp entry is 0.33 in Table 3 but its GO-1 (= Ex0) stamp overall is 0.13 in Tables 1 "
              "and 2; both are transcribed as printed.",
    "table2": "The paper's AVG column is the mean of the three tasks truncated, not rounded (GO-1: 2.06 / 3 = 0.687 "
              "is printed 0.68); transcribed as printed, our AVG is the plain mean.",
}


def components(variant: str) -> dict[str, bool | str]:
    """Table 3's component and format columns of a variant."""
    v = (VARIANTS | BASELINES)[variant]
    return {"gate": v.tactile_mode == "gated", "adaptive_cross_attention": v.tactile_mode == "gated",
            "direct": v.tactile_mode == "direct", "dual_stream": v.dual_stream,
            "format": "-" if v.tactile_mode == "none" else v.tactile_format}
