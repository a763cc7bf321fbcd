"""Population studies: many virtual participants, on one machine or a Dask cluster.

- :mod:`~fesmpc.studies.population`: population files and their seeded sampler;
- :mod:`~fesmpc.studies.study`: study files, the cross product of trials and their stable keys;
- :mod:`~fesmpc.studies.trial`: one trial as a worker runs it (plain data in, one row out);
- :mod:`~fesmpc.studies.store`: the rows in Parquet, written as trials complete (resume);
- :mod:`~fesmpc.studies.runner`: sequential, local processes or Dask.
"""

from .population import Population, SampledParticipant, population_from_dict
from .runner import StudyRun, run_study
from .store import ResultStore
from .study import EXAMPLE, METRICS, Study, TrialSpec, load_study, study_from_dict

__all__ = [
    "Population",
    "SampledParticipant",
    "population_from_dict",
    "StudyRun",
    "run_study",
    "ResultStore",
    "EXAMPLE",
    "METRICS",
    "Study",
    "TrialSpec",
    "load_study",
    "study_from_dict",
]
