"""Pieces that every study's configuration and outputs share."""

import numpy as np

from ..config import REQUIRED, Option, Table


def study_table(kind: str, name: str) -> Table:
    """The ``[study]`` table of a study of ``kind`` (its title defaulting to ``name``)."""
    return Table(
        {
            "kind": Option(str, kind, "study kind", choices=(kind,)),
            "name": Option(str, name, "title used in outputs"),
        },
        required=True,
    )


def subject_table() -> Table:
    """The ``[subject]`` table: body mass, stature and sex (de Leva's table)."""
    return Table(
        {
            "mass_kg": Option(float, REQUIRED, "body mass [kg]", positive=True),
            "stature_m": Option(float, REQUIRED, "body height [m]", positive=True),
            "sex": Option(str, "male", "selects de Leva's table", choices=("male", "female")),
        },
        doc="the subject (body mass, stature, sex)",
        required=True,
    )


def json_default(o):
    """``json.dumps`` hook for numpy scalars and arrays."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
