"""City navigation (the paper's StreetLearn benchmark) over procedurally generated cities.

:mod:`.city` holds the StreetLearn data model and the six named city styles, :mod:`.render`
the numpy panorama renderer, :mod:`.task` the authors' MDP, :mod:`.env` the TorchRL and
gymnasium envs (``vep/StreetNav-<City>-v0``, registered on import), :mod:`.demonstrator`
the shortest-path demonstrations and :mod:`.streetlearn` the reader of real StreetLearn data.
"""

from .city import (
    CITY_STYLES,
    DEFAULT_DISPLACEMENT,
    Buildings,
    City,
    CityStyle,
    bearing,
    canonical_city,
    generate_city,
    make_city,
)
from .env import StreetNavEnv, StreetNavGymEnv, build_street_nav, register_gym_envs
from .render import FacadeRenderer, PanoramaSource
from .task import ACTIONS, STATE_LAYOUT, STATE_SIZE, StreetNav

GYM_IDS = register_gym_envs()

__all__ = [
    "ACTIONS", "CITY_STYLES", "DEFAULT_DISPLACEMENT", "GYM_IDS", "STATE_LAYOUT", "STATE_SIZE", "Buildings", "City",
    "CityStyle", "FacadeRenderer", "PanoramaSource", "StreetNav", "StreetNavEnv", "StreetNavGymEnv", "bearing",
    "build_street_nav", "canonical_city", "generate_city", "make_city", "register_gym_envs",
]
