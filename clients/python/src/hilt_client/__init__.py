"""hilt's Python client.

- :class:`Client`: one typed method per route of the API (datasets, NDJSON uploads from any
  iterable, jobs with live events and :meth:`Client.wait_job`, policies, sessions, batch step,
  act, evaluate, feedback, tokens); refusals raise :class:`Problem`.
- :class:`Policy`: a trained policy acting from observations in a Gymnasium-style loop.
- :func:`dagger`, :func:`hg_dagger` (and :func:`h_bc`): interactive rounds whose teacher is
  your own object (:class:`Teacher`); :func:`hg_dagger_q`: hg-DAgger/Q rounds, the
  environment's rewards sent from your side, the options learnt by Q-learning on the server.
- :mod:`hilt_client.envs.bubblesort`: BubbleSort and its teacher, ported from hilt;
  :mod:`hilt_client.envs.corridor`: the README's hg-DAgger/Q corridor.
"""

from .client import Client
from .errors import HiltError, JobFailed, Problem, Timeout, UploadError
from .interactive import (
    Cost,
    DecisionRef,
    Feedback,
    Instance,
    PseudoReward,
    RoundResult,
    Segment,
    Teacher,
    TeacherBase,
    Trajectory,
    dagger,
    dagger_feedback,
    h_bc,
    hg_dagger,
    hg_dagger_feedback,
    hg_dagger_q,
    hg_dagger_q_feedback,
    roll_out,
)
from .policy import Action, EpisodeResult, Policy

__version__ = "0.1.0"

__all__ = [
    "Action",
    "Client",
    "Cost",
    "DecisionRef",
    "EpisodeResult",
    "Feedback",
    "HiltError",
    "Instance",
    "JobFailed",
    "Policy",
    "Problem",
    "PseudoReward",
    "RoundResult",
    "Segment",
    "Teacher",
    "TeacherBase",
    "Timeout",
    "Trajectory",
    "UploadError",
    "dagger",
    "dagger_feedback",
    "h_bc",
    "hg_dagger",
    "hg_dagger_feedback",
    "hg_dagger_q",
    "hg_dagger_q_feedback",
    "roll_out",
]
