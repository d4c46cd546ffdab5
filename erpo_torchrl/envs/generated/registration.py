"""Registration of the generated ids as levels, and what the rest of the project calls.

:func:`register_generated` registers an id (and its base instance) as a level and in gymnasium;
it is the resolver that :mod:`erpo_torchrl.envs.registry` calls on an id it does not know, so
that an id registers itself when first looked up. :func:`instance_id` and
:func:`generated_ids` write (and register) ids, :func:`describe` tells what an instance is,
and :func:`release_models` forgets the cached models of a sweep's past instances.
"""

from __future__ import annotations

from erpo_torchrl.envs.generated.garnet import garnet_instance, make_garnet
from erpo_torchrl.envs.generated.ids import (
    GARNET_GAMMA,
    GARNET_MAX_STEPS,
    LAKE_GAMMA,
    _generator,
    _kwargs,
    _parse_id,
    lake_max_steps,
    parse_generator,
)
from erpo_torchrl.envs.generated.lakes import lake_instance, make_random_lake
from erpo_torchrl.envs.registry import LevelSpec, get_level, register_level, register_resolver


def instance_id(generator: str, *, seed: int = 0, base: bool = False, **params) -> str:
    """The canonical id of an instance of ``generator`` (``"RandomLake"`` or ``"Garnet"``) with
    ``params`` (the fields of :class:`LakeParams` or :class:`GarnetParams`), registered.

    Examples:
        >>> from erpo_torchrl.envs.generated import instance_id
        >>> instance_id("Garnet", states=50, gap=(1, 5), seed=2)
        'erpo/Garnet-S50-A4-b3-c5-both-g1_5-s2-v0'
    """
    gen = _generator(generator)
    p = gen.params(seed=seed, **params).check()
    env_id = f"erpo/{gen.family}-{gen.name(p)}{'-base' if base else ''}-v0"
    register_generated(env_id)
    return env_id


def generated_ids(spec: str, seeds, *, base: bool = False) -> list[str]:
    """The ids of instances ``seeds`` (an iterable of ints) of the generator ``spec``
    (:func:`parse_generator`), registered: what ``erpo sweep --generated SPEC --instances``
    sweeps over.

    Examples:
        >>> from erpo_torchrl.envs.generated import generated_ids
        >>> generated_ids("Garnet:states=20,gap=1-5", [0, 1])
        ['erpo/Garnet-S20-A4-b3-c2-both-g1_5-s0-v0', 'erpo/Garnet-S20-A4-b3-c2-both-g1_5-s1-v0']
    """
    family, params = parse_generator(spec)
    return [instance_id(family, seed=seed, base=base, **params) for seed in seeds]


def register_generated(env_id: str) -> bool:
    """Registers a generated id as a level (and in gymnasium), its base instance too; returns
    whether ``env_id`` is a generated id. Nothing is drawn until the env is made.

    Raises:
        KeyError: a generated id with malformed or out-of-range parameters, saying which.
    """
    found = _parse_id(env_id)
    if found is None:
        return False
    gen, params, base = found
    base_id = f"erpo/{gen.family}-{gen.name(params)}-base-v0"
    lake = gen.family == "RandomLake"
    for level_id, is_base in ((base_id, True), (env_id, base)):
        register_level(LevelSpec(
            env_id=level_id, family=gen.family, level=-3,
            gamma=LAKE_GAMMA if lake else GARNET_GAMMA,
            max_steps=lake_max_steps(params.size) if lake else GARNET_MAX_STEPS,
            base_id=base_id, entry_point=make_random_lake if lake else make_garnet,
            kwargs={**_kwargs(params), "base": is_base},
        ))
    return True


register_resolver(register_generated)


def release_models() -> None:
    """Forgets the cached tabular models and base policies of every level (they are rebuilt on
    demand): a sweep over many large generated instances calls it after each run, or each one
    would keep its ``[S, A, S]`` tensors (200 MB apiece on a 50x50 lake)."""
    from erpo_torchrl.envs import registry

    registry.tabular_model.cache_clear()
    registry._base_policy.cache_clear()


def describe(env_id: str) -> dict:
    """What a generated instance is, drawing it if needed: its parameters, and for a lake its
    maps and shortest paths, for Garnet its changed pairs and gap; both with the exact ``V*``
    and base return found by the checks.

    Raises:
        KeyError: ``env_id`` is not a generated id.
    """
    found = _parse_id(env_id)
    if found is None:
        raise KeyError(f"{env_id!r} is not a generated id.")
    gen, params, base = found
    out = {"id": env_id, "generator": gen.family, "base": base,
           "base_id": get_level(env_id).base_id, **_kwargs(params)}
    if gen.family == "RandomLake":
        lake = lake_instance(params)
        out.update(base_map=list(lake.base), changed_map=list(lake.changed),
                   old_length=lake.old_length, new_length=lake.new_length,
                   detour=lake.new_length - lake.old_length)
        out["base_return_bound"] = lake.base_return_bound
    else:
        lake = garnet_instance(params)
        out.update(changed_pairs=[list(pair) for pair in lake.changed_pairs], gap=lake.gap)
    out.update(optimal_return=lake.optimal_return, base_return=lake.base_return,
               attempts=lake.attempts)
    return out
