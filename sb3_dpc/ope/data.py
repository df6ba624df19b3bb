"""
The RHC (SUPPORT right heart catheterisation) data as a one-step confounded decision problem, and a synthetic
stand-in with the same schema and a known effect (seed §4.2, appendix I.1).

State X = the baseline covariates, action A = ``swang1`` (1 = RHC), outcome Y (``t3d30``, days alive up to day 30,
by default), action-inducing proxies Z and outcome-inducing proxies W = chosen baseline covariates (they leave X).
Post-treatment columns and identifiers are never covariates. The file is read with the ``csv`` module (no pandas).

Two codings of the covariates (``covariates=``):

- ``"standard"`` (default): the 72 covariates of the standard analysis, the ``ATbounds::RHC`` coding after Hirano &
  Imbens (2001) that the proximal analyses of these data use (Tchetgen Tchetgen et al. 2024, Stat. Sci.; Liu et al.
  2024, AJE; Cui et al. 2023, JASA): X is these 72 columns less the proxies, 68 with Z = pafi1, paco21 and
  W = ph1, hema1. They are

  - 21 continuous measurements, as recorded: age, edu, das2d3pc, surv2md1, aps1, scoma1, wtkilo1, temp1, meanbp1,
    resp1, hrt1, pafi1, paco21, ph1, wblc1, hema1, sod1, pot1, crea1, bili1, alb1;
  - the 12 comorbidity indicators (cardiohx ... amihx), 0 / 1;
  - one 0 / 1 dummy per non-reference level, the reference being the most frequent level of the public file:
    sex (Male), dnr1 (No), the 10 admission diagnoses resp, card, neuro, gastr, renal, meta, hema, seps, trauma,
    ortho (No), cat1 (ARF; 8 dummies), ca (No; Yes = localised, Metastatic), ninsclas (Private; 5), race (white;
    black, other), income (Under $11k; 3);
  - cat2, the secondary disease category: its "NA" means *no* secondary category and is the reference of its 6
    dummies (not a missing value);
  - ``wtkilo1=0``: weight recorded as 0, i.e. missing (515 patients; wtkilo1 itself stays as recorded).

  adld3p (75 % "NA") and urin1 (53 % "NA") are not covariates of the standard analysis. Every other column must be
  complete; a level outside the schema is an error.
- ``"full"``: every baseline column (the 72 above less ``wtkilo1=0``, plus adld3p and urin1): every categorical
  one-hot over all its levels (two levels: one indicator), a continuous covariate with "NA" entries median-imputed
  with a ``<name>=NA`` indicator, "NA" of a categorical covariate a level of its own (77 columns with the standard
  proxies).

In both codings continuous columns (covariates and proxies) are standardised with the file's mean and standard
deviation (no integer codes or raw scales inside an RBF kernel; a linear model's effect of A is unchanged), 0 / 1
columns are kept as they are.

Two outcomes (``outcome=``): ``"t3d30"`` (the file's days alive up to day 30: days from admission to the recorded
death date, 30 for survivors) and ``"last_contact_30"`` = min(lstctdte - sadmdte, 30), the outcome the tutorials of
the standard analysis compute ("survival date clipped at 30 days"). They differ for 992 of the 5735 patients: for
981 deaths within 30 days the last contact date precedes the recorded death date (mostly by one day), and 11
survivors were last contacted before day 30.
"""

import csv
import io
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from sb3_dpc.utils import atomic_write_text

#: a raw table: column name -> (n,) array of the file's strings (stripped)
Table = dict[str, np.ndarray]

TREATMENT = "swang1"
OUTCOME = "t3d30"
TREATMENT_LEVELS: dict[str, int] = {"No RHC": 0, "RHC": 1}
MISSING = ("NA", "")

#: recorded after the treatment decision (or identifiers / calendar dates): never covariates
DROPPED: tuple[str, ...] = ("sadmdte", "dschdte", "dthdte", "lstctdte", "death", "dth30", "ptid")
CONTINUOUS: tuple[str, ...] = (
    "age", "edu", "surv2md1", "das2d3pc", "aps1", "scoma1", "meanbp1", "wblc1", "hrt1", "resp1", "temp1", "pafi1",
    "alb1", "hema1", "bili1", "crea1", "sod1", "pot1", "paco21", "ph1", "wtkilo1", "adld3p", "urin1",
)  # fmt: skip
#: 0/1 comorbidity indicators: kept as they are (not standardised)
BINARY: tuple[str, ...] = (
    "cardiohx", "chfhx", "dementhx", "psychhx", "chrpulhx", "renalhx", "liverhx", "gibledhx", "malighx", "immunhx",
    "transhx", "amihx",
)  # fmt: skip
CATEGORICAL: tuple[str, ...] = (
    "cat1", "cat2", "ca", "sex", "dnr1", "ninsclas", "resp", "card", "neuro", "gastr", "renal", "meta", "hema", "seps",
    "trauma", "ortho", "race", "income",
)  # fmt: skip
COVARIATES: tuple[str, ...] = CONTINUOUS + BINARY + CATEGORICAL
#: the columns of the public file, in its order
RHC_COLUMNS: tuple[str, ...] = (
    "cat1", "cat2", "ca", "sadmdte", "dschdte", "dthdte", "lstctdte", "death", "cardiohx", "chfhx", "dementhx",
    "psychhx", "chrpulhx", "renalhx", "liverhx", "gibledhx", "malighx", "immunhx", "transhx", "amihx", "age", "sex",
    "edu", "surv2md1", "das2d3pc", "t3d30", "dth30", "aps1", "scoma1", "meanbp1", "wblc1", "hrt1", "resp1", "temp1",
    "pafi1", "alb1", "hema1", "bili1", "crea1", "sod1", "pot1", "paco21", "ph1", "swang1", "wtkilo1", "dnr1",
    "ninsclas", "resp", "card", "neuro", "gastr", "renal", "meta", "hema", "seps", "trauma", "ortho", "adld3p",
    "urin1", "race", "income", "ptid",
)  # fmt: skip
REQUIRED: tuple[str, ...] = (TREATMENT, OUTCOME) + COVARIATES

#: the codings of the covariates (see the module docstring)
CODINGS: tuple[str, ...] = ("standard", "full")
#: the outcomes: the file's t3d30, or min(lstctdte - sadmdte, 30) as the standard analysis' tutorials compute it
OUTCOMES: tuple[str, ...] = ("t3d30", "last_contact_30")
#: continuous covariates of the standard analysis (ATbounds::RHC, after Hirano & Imbens 2001): not adld3p, urin1
STANDARD_CONTINUOUS: tuple[str, ...] = (
    "age", "edu", "das2d3pc", "surv2md1", "aps1", "scoma1", "wtkilo1", "temp1", "meanbp1", "resp1", "hrt1", "pafi1",
    "paco21", "ph1", "wblc1", "hema1", "sod1", "pot1", "crea1", "bili1", "alb1",
)  # fmt: skip
_NO_YES = ("No", "Yes")
#: the admission diagnosis categories (Yes / No)
ADMISSION_DIAGNOSES: tuple[str, ...] = ("resp", "card", "neuro", "gastr", "renal", "meta", "hema", "seps", "trauma", "ortho")
#: categorical covariates of the standard analysis: (reference level, every level); one dummy per other level
STANDARD_LEVELS: dict[str, tuple[str, tuple[str, ...]]] = {
    "sex": ("Male", ("Female", "Male")),
    "dnr1": ("No", _NO_YES),
    **{name: ("No", _NO_YES) for name in ADMISSION_DIAGNOSES},
    "cat1": ("ARF", ("ARF", "CHF", "COPD", "Cirrhosis", "Colon Cancer", "Coma", "Lung Cancer", "MOSF w/Malignancy",
                     "MOSF w/Sepsis")),
    "ca": ("No", ("No", "Yes", "Metastatic")),
    "ninsclas": ("Private", ("Medicaid", "Medicare", "Medicare & Medicaid", "No insurance", "Private",
                             "Private & Medicare")),
    "race": ("white", ("black", "other", "white")),
    "income": ("Under $11k", ("$11-$25k", "$25-$50k", "> $50k", "Under $11k")),
    # "NA" = no secondary disease category: the reference, not a missing value
    "cat2": ("NA", ("NA", "Cirrhosis", "Colon Cancer", "Coma", "Lung Cancer", "MOSF w/Malignancy", "MOSF w/Sepsis")),
}  # fmt: skip
STANDARD_COVARIATES: tuple[str, ...] = STANDARD_CONTINUOUS + BINARY + tuple(STANDARD_LEVELS)
#: the derived indicator of the standard coding: weight recorded as 0 (missing)
WEIGHT_MISSING = "wtkilo1=0"

#: default location of the data: ``<repo>/../shared/data/rhc/rhc.csv``
DEFAULT_RHC_PATH = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "rhc" / "rhc.csv"


class ProximalData(NamedTuple):
    """
    A one-step confounded decision problem with proxies: the arrays every off-policy estimator reads.

    :param x: (n, dx) encoded state covariates X (float32)
    :param action: (n,) treatment A in {0, 1} (float32)
    :param outcome: (n,) outcome Y (float32, the file's units: days)
    :param proxy_z: (n, dz) encoded action-inducing proxies Z
    :param proxy_w: (n, dw) encoded outcome-inducing proxies W
    :param x_names: feature name of every column of ``x``
    :param z_names: feature name of every column of ``proxy_z``
    :param w_names: feature name of every column of ``proxy_w``
    :param patient: (n,) the patient each row is (a copy of), for resamples with repeated rows; None: row i is
        patient i
    """

    x: np.ndarray
    action: np.ndarray
    outcome: np.ndarray
    proxy_z: np.ndarray
    proxy_w: np.ndarray
    x_names: tuple[str, ...]
    z_names: tuple[str, ...]
    w_names: tuple[str, ...]
    patient: np.ndarray | None = None

    @property
    def n_rows(self) -> int:
        return self.x.shape[0]

    @property
    def patients(self) -> np.ndarray:
        """(n,) the patient of every row (``patient``, or 0 ... n - 1)."""
        return np.arange(self.n_rows) if self.patient is None else self.patient

    def index(self, rows: np.ndarray | slice) -> "ProximalData":
        """
        The rows ``rows`` (index array, boolean mask or slice; an index may repeat, as in a bootstrap resample) of
        every array; names unchanged, ``patient`` records which patient each new row is.
        """
        return self._replace(
            x=self.x[rows],
            action=self.action[rows],
            outcome=self.outcome[rows],
            proxy_z=self.proxy_z[rows],
            proxy_w=self.proxy_w[rows],
            patient=self.patients[rows],
        )


def _is_number(value: str) -> bool:
    try:
        float(value)
    except ValueError:
        return False
    return True


def _examples(values: np.ndarray, limit: int = 3) -> str:
    return ", ".join(repr(str(value)) for value in np.unique(values)[:limit])


def validate_table(table: Mapping[str, np.ndarray], source: str = "the table") -> None:
    """
    Raise ValueError unless ``table`` has every required RHC column with the expected type.

    Required: the treatment (values "RHC" / "No RHC"), the outcome (numeric, complete) and every covariate;
    continuous covariates must be numeric or "NA", binary covariates 0 / 1 or "NA". Dropped (post-treatment)
    columns and unknown extra columns are optional and ignored.

    :param table: column name -> string values
    :param source: what to call the table in errors (e.g. its path)
    """
    missing = [name for name in REQUIRED if name not in table]
    if missing:
        raise ValueError(f"{source} is missing required column(s) {missing}; the RHC schema needs {list(REQUIRED)}")
    lengths = {len(values) for values in table.values()}
    if len(lengths) != 1:
        raise ValueError(f"{source}: columns have different lengths {sorted(lengths)}")
    treatment = np.asarray(table[TREATMENT])
    bad = treatment[~np.isin(treatment, list(TREATMENT_LEVELS))]
    if bad.size:
        raise ValueError(f"{source}: {TREATMENT} must be one of {list(TREATMENT_LEVELS)}, got {_examples(bad)}")
    outcome = np.asarray(table[OUTCOME])
    bad = outcome[[not _is_number(value) for value in outcome]]
    if bad.size:
        raise ValueError(f"{source}: the outcome {OUTCOME} must be numeric without missing values, got {_examples(bad)}")
    non_numeric = {}
    for name in CONTINUOUS:
        values = np.asarray(table[name])
        bad = values[[value not in MISSING and not _is_number(value) for value in values]]
        if bad.size:
            non_numeric[name] = _examples(bad)
    if non_numeric:
        details = "; ".join(f"{name}: {values}" for name, values in non_numeric.items())
        raise ValueError(f"{source}: continuous column(s) {list(non_numeric)} have non-numeric values ({details})")
    for name in BINARY:
        values = np.asarray(table[name])
        bad = values[~np.isin(values, ["0", "1", *MISSING])]
        if bad.size:
            raise ValueError(f"{source}: binary column {name} must hold 0 / 1 (or NA), got {_examples(bad)}")


def read_rhc_csv(path: str | os.PathLike[str] = DEFAULT_RHC_PATH) -> Table:
    """
    Read and validate an RHC csv file (header row, comma separated, "NA" for missing values).

    :param path: the csv file (default: ``../shared/data/rhc/rhc.csv`` next to the repository)
    :return: column name -> (n,) array of stripped strings
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"RHC data not found at {path}; pass the csv path (CLI: --data PATH)")
    with path.open(newline="") as handle:
        reader = csv.reader(handle)
        header = [name.strip().strip('"') for name in next(reader)]
        rows = [[value.strip() for value in row] for row in reader if row]
    if header and header[0] == "":
        # the public rhc.csv with its unnamed index column
        header, rows = header[1:], [row[1:] for row in rows]
    if any(len(row) != len(header) for row in rows):
        raise ValueError(f"{path}: every row must have the {len(header)} fields of the header")
    columns = np.array(rows, dtype=str).reshape(len(rows), len(header)).T
    table = {name: columns[i] for i, name in enumerate(header)}
    validate_table(table, str(path))
    return table


def write_rhc_csv(table: Mapping[str, np.ndarray], path: str | os.PathLike[str]) -> None:
    """
    Write a table (e.g. the synthetic stand-in) as csv, columns in the table's order.

    :param table: column name -> (n,) values
    :param path: destination file
    """
    names = list(table)
    handle = io.StringIO(newline="")
    writer = csv.writer(handle)
    writer.writerow(names)
    writer.writerows(zip(*(np.asarray(table[name]).astype(str) for name in names), strict=True))
    atomic_write_text(path, handle.getvalue())


def _encode_full(table: Mapping[str, np.ndarray], names: Sequence[str]) -> tuple[np.ndarray, tuple[str, ...]]:
    """Encoded (n, d) float32 features and their names for the covariates ``names`` (the ``"full"`` coding)."""
    n = len(table[OUTCOME])
    features: list[np.ndarray] = []
    feature_names: list[str] = []
    for name in names:
        values = np.asarray(table[name])
        missing = np.isin(values, MISSING)
        if name in CATEGORICAL:
            values = np.where(missing, "NA", values)
            levels = sorted(set(values.tolist()))
            # two levels -> one indicator; more -> one column per level (one-hot)
            for level in levels[1:] if len(levels) == 2 else levels:
                features.append((values == level).astype(np.float32))
                feature_names.append(f"{name}={level}")
            continue
        numeric = np.zeros(n, np.float64)
        numeric[~missing] = values[~missing].astype(np.float64)
        if missing.any():
            numeric[missing] = np.median(numeric[~missing]) if (~missing).any() else 0.0
        features.append(_standardised(numeric) if name in CONTINUOUS else numeric.astype(np.float32))
        feature_names.append(name)
        if missing.any():
            features.append(missing.astype(np.float32))
            feature_names.append(f"{name}=NA")
    matrix = np.stack(features, axis=1) if features else np.zeros((n, 0), np.float32)
    return matrix, tuple(feature_names)


def _standardised(values: np.ndarray) -> np.ndarray:
    std = values.std()
    return ((values - values.mean()) / (std if std > 0 else 1.0)).astype(np.float32)


def _encode_standard(table: Mapping[str, np.ndarray], names: Sequence[str]) -> tuple[np.ndarray, tuple[str, ...]]:
    """Encoded (n, d) float32 features and their names for the covariates ``names`` (the ``"standard"`` coding)."""
    n = len(table[OUTCOME])
    features: list[np.ndarray] = []
    feature_names: list[str] = []
    for name in names:
        values = np.asarray(table[name])
        if name in STANDARD_LEVELS:
            reference, levels = STANDARD_LEVELS[name]
            unknown = sorted(set(values.tolist()) - set(levels))
            if unknown:
                raise ValueError(
                    f"{name} has level(s) {unknown} outside the standard coding's {list(levels)}; use covariates='full'"
                )
            for level in levels:
                if level != reference:
                    features.append((values == level).astype(np.float32))
                    feature_names.append(f"{name}={level}")
            continue
        missing = np.isin(values, MISSING)
        if missing.any():
            raise ValueError(
                f"{name} has {int(missing.sum())} missing value(s): the standard coding needs it complete; "
                "use covariates='full' (median imputation with a missingness indicator)"
            )
        numeric = values.astype(np.float64)
        features.append(_standardised(numeric) if name in CONTINUOUS else numeric.astype(np.float32))
        feature_names.append(name)
    matrix = np.stack(features, axis=1) if features else np.zeros((n, 0), np.float32)
    return matrix, tuple(feature_names)


def coding_covariates(covariates: str) -> tuple[str, ...]:
    """
    The baseline columns a coding uses, in the order of its features.

    :param covariates: "standard" or "full"
    """
    if covariates not in CODINGS:
        raise ValueError(f"unknown covariate coding {covariates!r}; allowed: {list(CODINGS)}")
    return STANDARD_COVARIATES if covariates == "standard" else COVARIATES


def proxy_candidates(table: Mapping[str, np.ndarray], covariates: str = "standard") -> tuple[str, ...]:
    """
    The covariates that may serve as proxies: those of the coding with no missing values, in its order.

    :param table: the raw table
    :param covariates: "standard" or "full"
    """
    return tuple(
        name for name in coding_covariates(covariates) if name in table and not np.isin(np.asarray(table[name]), MISSING).any()
    )


def rhc_outcome(table: Mapping[str, np.ndarray], outcome: str = "t3d30") -> np.ndarray:
    """
    (n,) float32 outcome Y in days.

    :param table: the raw table
    :param outcome: "t3d30" (the file's column) or "last_contact_30" (min(lstctdte - sadmdte, 30))
    """
    if outcome not in OUTCOMES:
        raise ValueError(f"unknown outcome {outcome!r}; allowed: {list(OUTCOMES)}")
    if outcome == "t3d30":
        return np.asarray(table[OUTCOME]).astype(np.float32)
    dates = {}
    for name in ("sadmdte", "lstctdte"):
        if name not in table:
            raise ValueError(f"outcome 'last_contact_30' needs the column {name!r}, which the table lacks")
        values = np.asarray(table[name])
        bad = values[[not _is_number(value) for value in values]]
        if bad.size:
            raise ValueError(f"outcome 'last_contact_30' needs numeric {name} dates, got {_examples(bad)}")
        dates[name] = values.astype(np.float64)
    return np.minimum(dates["lstctdte"] - dates["sadmdte"], 30.0).astype(np.float32)


def encode_rhc(
    table: Mapping[str, np.ndarray],
    proxy_z: Sequence[str],
    proxy_w: Sequence[str],
    covariates: str = "standard",
    outcome: str = "t3d30",
) -> ProximalData:
    """
    Encode a validated table into X, A, Y, Z, W; the proxies leave the state X (see the module docstring for the
    codings and outcomes).

    :param table: the raw table (:func:`read_rhc_csv` or :func:`make_synthetic_rhc`)
    :param proxy_z: action-inducing proxy columns (e.g. ``("pafi1", "paco21")``)
    :param proxy_w: outcome-inducing proxy columns (e.g. ``("ph1", "hema1")``)
    :param covariates: "standard" (the 72-covariate coding of the standard analysis) or "full" (every baseline
        column, one-hot, with missingness indicators)
    :param outcome: "t3d30" or "last_contact_30"
    """
    validate_table(table)
    names = coding_covariates(covariates)
    y = rhc_outcome(table, outcome)
    if len(proxy_z) == 0 or len(proxy_w) == 0:
        raise ValueError(f"need at least one proxy of each kind, got Z = {list(proxy_z)} and W = {list(proxy_w)}")
    overlap = sorted(set(proxy_z) & set(proxy_w))
    if overlap:
        raise ValueError(f"a column cannot be both an action- and an outcome-inducing proxy: {overlap}")
    allowed = proxy_candidates(table, covariates)
    unknown = [name for name in (*proxy_z, *proxy_w) if name not in allowed]
    if unknown:
        raise ValueError(
            f"proxy column(s) {unknown} are not complete baseline covariates of the {covariates!r} coding (unknown, "
            f"post-treatment or with missing values); allowed: {list(allowed)}"
        )
    encode = _encode_standard if covariates == "standard" else _encode_full
    z, z_names = encode(table, proxy_z)
    w, w_names = encode(table, proxy_w)
    x, x_names = encode(table, [name for name in names if name not in (*proxy_z, *proxy_w)])
    if covariates == "standard":
        weight = np.asarray(table["wtkilo1"]).astype(np.float64)
        x, x_names = np.concatenate([x, (weight == 0)[:, None].astype(np.float32)], axis=1), (*x_names, WEIGHT_MISSING)
    return ProximalData(
        x=x,
        action=np.array([TREATMENT_LEVELS[value] for value in table[TREATMENT]], dtype=np.float32),
        outcome=y,
        proxy_z=z,
        proxy_w=w,
        x_names=x_names,
        z_names=z_names,
        w_names=w_names,
    )


def load_rhc(
    path: str | os.PathLike[str] = DEFAULT_RHC_PATH,
    proxy_z: Sequence[str] = ("pafi1", "paco21"),
    proxy_w: Sequence[str] = ("ph1", "hema1"),
    covariates: str = "standard",
    outcome: str = "t3d30",
) -> ProximalData:
    """
    Read, validate and encode the RHC file (default: the standard proximal analysis, REFERENCE.md: Z = pafi1,
    paco21, W = ph1, hema1, the 68 remaining covariates of the standard coding).

    :param path: the csv file
    :param proxy_z: action-inducing proxy columns
    :param proxy_w: outcome-inducing proxy columns
    :param covariates: "standard" or "full" (see the module docstring)
    :param outcome: "t3d30" or "last_contact_30"
    """
    return encode_rhc(read_rhc_csv(path), proxy_z, proxy_w, covariates, outcome)


# ---------------------------------------------------------------------------------------------------------
# synthetic stand-in
#: rough plausible (mean, sd) of the continuous covariates, made up for the synthetic data (not fitted to RHC)
_SYNTHETIC_SCALES: dict[str, tuple[float, float]] = {
    "age": (61.0, 16.0), "edu": (11.7, 3.1), "surv2md1": (0.59, 0.2), "das2d3pc": (20.5, 5.3),
    "aps1": (55.0, 20.0), "scoma1": (21.0, 30.0), "meanbp1": (78.0, 38.0), "wblc1": (15.6, 11.9),
    "hrt1": (115.0, 41.0), "resp1": (28.0, 14.0), "temp1": (37.6, 1.8), "pafi1": (222.0, 114.0),
    "alb1": (3.1, 0.8), "hema1": (31.9, 8.4), "bili1": (2.3, 4.8), "crea1": (2.1, 2.0), "sod1": (137.0, 7.7),
    "pot1": (4.1, 1.0), "paco21": (38.8, 13.2), "ph1": (7.39, 0.11), "wtkilo1": (67.8, 29.1),
    "adld3p": (1.2, 1.8), "urin1": (2192.0, 1530.0),
}  # fmt: skip
_SYNTHETIC_LEVELS: dict[str, tuple[str, ...]] = {
    "cat1": ("ARF", "CHF", "COPD", "Cirrhosis", "Colon Cancer", "Coma", "Lung Cancer", "MOSF w/Malignancy", "MOSF w/Sepsis"),
    "cat2": ("Cirrhosis", "Colon Cancer", "Coma", "Lung Cancer", "MOSF w/Malignancy", "MOSF w/Sepsis"),
    "ca": ("No", "Yes", "Metastatic"),
    "sex": ("Female", "Male"),
    "ninsclas": ("Medicaid", "Medicare", "Medicare & Medicaid", "No insurance", "Private", "Private & Medicare"),
    "race": ("black", "other", "white"),
    "income": ("$11-$25k", "$25-$50k", "> $50k", "Under $11k"),
}  # fmt: skip
#: proxies of the synthetic problem: noisy measurements of the hidden confounder U
SYNTHETIC_Z: tuple[str, ...] = ("pafi1", "paco21", "wtkilo1", "hrt1")
SYNTHETIC_W: tuple[str, ...] = ("ph1", "hema1", "age")


class SyntheticTruth(NamedTuple):
    """
    Population values of the synthetic problem (Monte Carlo over a large independent sample).

    :param always: E[Y(1)]
    :param never: E[Y(0)]
    :param factual: E[Y], the value of the clinicians' (observed) policy
    """

    always: float
    never: float
    factual: float

    @property
    def ate(self) -> float:
        return self.always - self.never


def _synthetic_draws(
    n: int, rng: np.random.Generator, effect: float, confounding: float, proxy_noise: float
) -> dict[str, np.ndarray]:
    """Latent and observed draws of the synthetic structural model (see :func:`make_synthetic_rhc`)."""
    u = rng.standard_normal(n)
    draws: dict[str, np.ndarray] = {"u": u}
    for name in CONTINUOUS:
        if name in SYNTHETIC_Z or name in SYNTHETIC_W:
            # a proxy: U plus measurement error
            draws[name] = (u + proxy_noise * rng.standard_normal(n)) / np.sqrt(1.0 + proxy_noise**2)
        else:
            draws[name] = rng.standard_normal(n)
    # ca, a categorical outcome-inducing proxy: severity grows with U
    draws["ca"] = np.digitize(u + proxy_noise * rng.standard_normal(n), [0.5, 1.5])
    # treatment: the hidden U drives it strongly, the proxy pafi1 and the observed aps1 a little
    logits = -0.5 + confounding * u + 0.5 * draws["pafi1"] + 0.3 * draws["aps1"]
    draws["action"] = (rng.random(n) < 1.0 / (1.0 + np.exp(-logits))).astype(float)
    # outcome: additive in the treatment effect, the hidden U and the observed aps1 (a measured confounder)
    baseline = 22.0 - confounding * 3.0 * u - 1.5 * draws["aps1"] + 2.0 * rng.standard_normal(n)
    draws["y0"], draws["y1"] = baseline, baseline + effect
    return draws


def make_synthetic_rhc(
    n: int = 2000,
    seed: int = 0,
    effect: float = 2.0,
    confounding: float = 1.5,
    proxy_noise: float = 1.0,
    noise_covariates: bool = True,
    truth_samples: int = 200_000,
) -> tuple[Table, SyntheticTruth]:
    """
    A synthetic table with the RHC schema (all 62 columns, "NA" entries in cat2 / adld3p / urin1 / dthdte) and
    a known confounded effect: a hidden U ~ N(0, 1) raises the chance of treatment (logit slope
    ``confounding``) and shortens survival (-3 ``confounding`` days per unit); the treatment adds ``effect``
    days. Z = pafi1, paco21, wtkilo1, hrt1 and W = ph1, hema1, age (each U plus a measurement error)
    and ca (an ordinal of U plus noise) are the proxies; the other covariates are noise, except aps1, a
    measured confounder. Y is not clipped to the real 2-30 day range.

    :param n: rows
    :param seed: seed of the draws
    :param effect: treatment effect E[Y(1) - Y(0)] in days
    :param confounding: strength of the hidden confounding (0: none)
    :param proxy_noise: standard deviation of each proxy's measurement error relative to U's
    :param noise_covariates: draw the covariates that play no part in the model as independent noise (True, about
        70 encoded nuisance dimensions) or hold them constant (False; the "NA" patterns stay random)
    :param truth_samples: Monte Carlo rows for the population truth
    :return: the table (strings, as read from a csv) and the population truth
    """
    if n < 10:
        raise ValueError(f"n must be >= 10, got {n}")
    rng = np.random.default_rng(seed)
    draws = _synthetic_draws(n, rng, effect, confounding, proxy_noise)
    table: Table = {}
    for name in _SYNTHETIC_LEVELS:
        table[name] = rng.choice(_SYNTHETIC_LEVELS[name], size=n)
    table["ca"] = np.array(_SYNTHETIC_LEVELS["ca"])[draws["ca"]]
    for name in BINARY:
        table[name] = (rng.random(n) < 0.15).astype(int).astype(str)
    for name in ("resp", "card", "neuro", "gastr", "renal", "meta", "hema", "seps", "trauma", "ortho", "dnr1"):
        table[name] = np.where(rng.random(n) < 0.3, "Yes", "No")
    for name, (mean, sd) in _SYNTHETIC_SCALES.items():
        table[name] = np.char.mod("%.5f", mean + sd * draws[name])
    if not noise_covariates:
        for name in COVARIATES:
            if name not in (*SYNTHETIC_Z, *SYNTHETIC_W, "ca", "aps1"):
                table[name] = np.full(n, table[name][0])
    for name, rate in (("cat2", 0.8), ("adld3p", 0.75), ("urin1", 0.5)):
        table[name] = np.where(rng.random(n) < rate, "NA", table[name])
    outcome = np.where(draws["action"] == 1, draws["y1"], draws["y0"])
    table[TREATMENT] = np.where(draws["action"] == 1, "RHC", "No RHC")
    table[OUTCOME] = np.char.mod("%.4f", outcome)
    table["dth30"] = np.where(outcome < 30, "Yes", "No")
    table["death"] = table["dth30"]
    for name in ("sadmdte", "dschdte", "lstctdte"):
        table[name] = (11000 + rng.integers(0, 1500, size=n)).astype(str)
    table["dthdte"] = np.where(table["dth30"] == "Yes", table["dschdte"], "NA")
    table["ptid"] = np.char.zfill(np.arange(1, n + 1).astype(str), 5)
    table = {name: table[name] for name in RHC_COLUMNS}
    population = _synthetic_draws(truth_samples, np.random.default_rng(seed + 1), effect, confounding, proxy_noise)
    factual = np.where(population["action"] == 1, population["y1"], population["y0"])
    truth = SyntheticTruth(float(population["y1"].mean()), float(population["y0"].mean()), float(factual.mean()))
    return table, truth
