"""Run and study configuration: frozen dataclasses, TOML loading, validation.

A study file (TOML) has three tables:

    [study]  name = "paper"            # the MLflow experiment name
    [run]    lr = 1e-4 ...             # base RunConfig values (paper defaults otherwise)
    [grid]   algorithm = ["dqn", ...]  # axes: any RunConfig field given as a list

Every error is a ``ConfigError`` whose message is one line naming the key. A field of choices
has a ``Literal`` type (``Algorithm``, ``Memory``, ``Precision``, ...) that lists them.

``run`` holds the fields (``RunFields``), ``values`` the checks of their values and
``RunConfig``, ``study`` the study files; each imports only those before it. Import from
``pongexp.config``.
"""

from pongexp.config.run import (
    FIELDS,
    LABELS,
    MAX_REPLAY,
    MAX_SEED,
    METHODS,
    Algorithm,
    ConfigError,
    Device,
    Loss,
    Memory,
    Precision,
    Register,
    SarsaNextAction,
    method_label,
)
from pongexp.config.study import MAX_CELLS, StudyConfig, load_study
from pongexp.config.values import (
    STUDY_NAME,
    RunConfig,
    check_study_name,
    config_from_params,
    is_count,
    is_int,
    is_real,
    make_config,
    parse_override,
    seed_of_tag,
)

__all__ = [
    "FIELDS",
    "LABELS",
    "MAX_CELLS",
    "MAX_REPLAY",
    "MAX_SEED",
    "METHODS",
    "STUDY_NAME",
    "Algorithm",
    "ConfigError",
    "Device",
    "Loss",
    "Memory",
    "Precision",
    "Register",
    "RunConfig",
    "SarsaNextAction",
    "StudyConfig",
    "check_study_name",
    "config_from_params",
    "is_count",
    "is_int",
    "is_real",
    "load_study",
    "make_config",
    "method_label",
    "parse_override",
    "seed_of_tag",
]
