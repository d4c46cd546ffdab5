"""Generated changed environments: random lakes and Garnet MDPs, each with a random change.

The shipped families have 15 hand-made changed levels; this package draws as many changed
environments as wanted from a few parameters, so that a default can be judged on a distribution
of changes. Every instance is a level like the families' (an exact tabular model, value
iteration's base policy, ``erpo train``/``erpo sweep``), named by an id that carries all its
parameters, so that the id alone rebuilds it, in any process:

- ``erpo/RandomLake-n<size>-<kind>-d<detour>-h<holes>-p<slip>-s<seed>-v0``: an ``n x n``
  FrozenLake (gymnasium's ``FrozenLakeEnv`` on a generated map; 5 <= n <= 50: a 4x4 lake holds no
  detour between opposite corners) whose start and goal are opposite corners, with random holes
  (each cell a hole with probability ``holes``, a shortest path kept open), and a change that
  adds holes so that the shortest path from the start to the goal becomes exactly ``detour``
  steps longer (``detour`` rounded up to an even number: a grid is bipartite, so every path
  between two cells has the parity of their distance). Kinds:
  ``wall`` (two barriers across the lake, each open at one cell, the second gap ``detour / 2``
  cells back towards the start's side: a corridor walked against the base policy), ``serpentine``
  (several such barriers, a corridor that turns back and forth) and ``holes`` (single holes put
  one at a time on the current shortest paths, most-used cells first, until the shortest path
  is ``detour`` longer). ``slip`` is the probability that a move goes to one of the two
  perpendicular directions instead (half each; gymnasium's slippery lake is ``slip = 2/3``);
  ``p0`` is deterministic. Discount 0.99, cap ``max(100, 2 n^2)`` steps.
- ``erpo/Garnet-S<states>-A<actions>-b<branching>-c<changes>-<kind>-g<lo>[_<hi>]-s<seed>-v0``: a
  Garnet MDP (Archibald et al. 1995): every ``(s, a)`` leads to ``branching`` distinct random
  states with probabilities drawn uniformly from the simplex, and pays a reward drawn uniformly
  from [0, 1); episodes start uniformly at random and never end before the cap (100 steps,
  discount 0.9). The change redraws, in ``changes`` random states, the base policy's action:
  its successors and probabilities (``trans``), its reward (``reward``) or both (``both``); a
  draw is kept only if the base policy's return on the changed MDP lies between ``lo``% and
  ``hi``% below the new ``V*`` (``g1``: at least 1%, the default; ``g1_5``: the near-optimal
  variant, within 1-5%), else it is redrawn.

The same id with ``-base`` before ``-v0`` is the unchanged instance, where the base policy (value
iteration) is optimal: it is every instance's ``base_id``. A parameter left out of an id takes
its default (``erpo/RandomLake-n8-d10-s3-v0`` is the canonical
``erpo/RandomLake-n8-wall-d10-h0.1-p0-s3-v0``), in any order. Ids are registered when first
looked up (:func:`~erpo_torchrl.envs.get_level`, ``env_id in level_ids()``,
:func:`~erpo_torchrl.envs.tabular_model`) or by :func:`register_generated`; ``gym.make`` of an
id needs one of those first. An instance is drawn when its env is first made (cached per
process), and checked: the new shortest path is exactly the target longer (lakes), and the base
policy's exact return on the changed instance is below the exact ``V*``, by ``lo``% to ``hi``%
for Garnet (value iteration and exact evaluation on the successor table of both: the dense
tabular model's values up to rounding; on a slippery lake, whose exact ties are broken by
rounding, for every way of breaking them); a draw that fails a check is replaced by the next
(``attempts`` counts them).

The package's modules: :mod:`~erpo_torchrl.envs.generated.ids` (the parameters, the id grammar
and its parsing), :mod:`~erpo_torchrl.envs.generated.lakes` (the random lakes),
:mod:`~erpo_torchrl.envs.generated.garnet` (the Garnet MDPs),
:mod:`~erpo_torchrl.envs.generated.tables` (the successor tables the checks compute on) and
:mod:`~erpo_torchrl.envs.generated.registration` (the registration of the ids, the resolver
hooked into :mod:`erpo_torchrl.envs.registry`, :func:`generated_ids` and :func:`describe`);
this one re-exports their public names.

Examples:
    >>> from erpo_torchrl.envs import base_policy, get_level, tabular_model
    >>> from erpo_torchrl.envs.generated import generated_ids
    >>> ids = generated_ids("RandomLake:size=6,detour=4", range(2)); ids[0]
    'erpo/RandomLake-n6-wall-d4-h0.1-p0-s0-v0'
    >>> get_level(ids[0]).base_id
    'erpo/RandomLake-n6-wall-d4-h0.1-p0-s0-base-v0'
    >>> tabular_model(ids[0]).n_states, tuple(base_policy(ids[0]).shape)
    (36, (36, 4))
"""

from erpo_torchrl.envs.generated.garnet import (
    GarnetEnv,
    GarnetInstance,
    garnet_instance,
    make_garnet,
)
from erpo_torchrl.envs.generated.ids import (  # noqa: F401  (the kinds, MAX_ATTEMPTS too)
    GARNET_GAMMA,
    GARNET_KINDS,
    GARNET_MAX_STEPS,
    GENERATORS,
    LAKE_GAMMA,
    LAKE_KINDS,
    MAX_ATTEMPTS,
    GarnetParams,
    LakeParams,
    is_generated,
    lake_max_steps,
    parse_generator,
)
from erpo_torchrl.envs.generated.lakes import LakeInstance, lake_instance, make_random_lake
from erpo_torchrl.envs.generated.registration import (
    describe,
    generated_ids,
    instance_id,
    register_generated,
    release_models,
)

__all__ = [
    "GARNET_GAMMA",
    "GARNET_MAX_STEPS",
    "GENERATORS",
    "LAKE_GAMMA",
    "GarnetEnv",
    "GarnetInstance",
    "GarnetParams",
    "LakeInstance",
    "LakeParams",
    "describe",
    "garnet_instance",
    "generated_ids",
    "instance_id",
    "is_generated",
    "lake_instance",
    "make_garnet",
    "make_random_lake",
    "parse_generator",
    "register_generated",
    "release_models",
]
