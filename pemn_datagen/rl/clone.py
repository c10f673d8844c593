"""The warm start: the rule driver behaviour-cloned into a policy's actor and normaliser,
cached per level and actor kind (``population/level=<L>/bc-<kind>-<key>/``), with the best
of several candidate clones kept where the spec asks for them."""

from __future__ import annotations

import copy
import json
import logging
from pathlib import Path

import torch

from ..config import ONCOMING_MIN_MPS, Spec
from ..io import atomic_dir, atomic_write_text, content_key
from ..layout import Layout
from .checkpoints import RECORD_KEY, check_recorded, file_record, load_state, save_state
from .jobs import _ONCOMING
from .ppo import Policy, behaviour_clone

log = logging.getLogger(__name__)


def clone_dir(spec: Spec, level: int, policy: Policy, root: Path) -> Path:
    """Where the warm start of this level and actor kind is cached, keyed by what it fits."""
    tr = spec.training
    kind = "conditioned" if policy.conditioned else "plain"
    samples = tr.clone_samples(policy.conditioned, level)
    payload = {
        "engine": spec.engine.model_dump(mode="json"),
        "level": spec.level(level).model_dump(mode="json"),
        "personality": spec.personality.model_dump(mode="json"),
        "bc": [samples, tr.bc_epochs, tr.bc_rounds, tr.seed, tr.num_envs, tr.threads],
        "net": [policy.obs_dim, policy.hidden, policy.conditioned, tr.ppo.init_log_std],
    }
    if policy.conditioned:
        payload["prior"] = tr.bc_prior.model_dump(mode="json", exclude={_ONCOMING})
        onc = tr.bc_prior.oncoming_min(level)
        if onc != ONCOMING_MIN_MPS:  # in the key only when set, as the weight below
            payload["prior"][_ONCOMING] = onc
    weight = tr.over_accel_weight(level)
    if weight != 1.0:  # in the key only when set: clones from before the setting keep theirs
        payload["over_accel_weight"] = weight
    if tr.bc_lr_schedule != "constant":  # in the key only when set, as the weight above
        payload["lr_schedule"] = tr.bc_lr_schedule
    key = content_key(payload)
    return Layout(root).job(level, f"bc-{kind}-{key}")


def warm_start(
    spec: Spec, level: int, policy: Policy, root: Path
) -> tuple[list[float], dict | None]:
    """Behaviour-clone the rule driver into the policy's actor and normaliser, once per level
    and actor kind: the clone is cached (``bc-<kind>-<key>/``) and shared by every job that
    starts from it (the PeMN base and the three baselines). For the personality-conditioned
    clone with ``training.bc_candidates`` k > 1 on this level, k clones are fitted (seeds
    training.seed x k + i, each cached as with that seed) and the best on validation maps is
    kept. Returns the kept clone's mean squared error by DAgger round and, with candidates,
    the record of their scores and the choice."""
    tr = spec.training
    k = tr.clone_candidates(level) if policy.conditioned else 1
    if k == 1:
        return fit_clone(spec, level, policy, root), None
    cands, best = [], None
    for i in range(k):
        cand, mse, name, seed, score = fit_candidate(spec, level, policy, root, i)
        cands.append({"clone": name, "seed": seed, **score})
        rank = (score["success"], -score["collision"])
        if best is None or rank > best[0]:
            best = (rank, cand, mse, name)
    policy.load_state_dict(best[1].state_dict())
    record = {"split": "val", "seed": tr.seed, "episodes_per_pair": tr.bc_candidate_episodes,
              "score": "mean success (ties: collision)", "candidates": cands,
              "chosen": best[3]}  # fmt: skip
    return best[2], record


def fit_candidate(
    spec: Spec, level: int, policy: Policy, root: Path, i: int
) -> tuple[Policy, list[float], str, int, dict]:
    """Candidate ``i`` of the level's conditioned clone (seed training.seed x k + i), fitted
    and scored on this seed's validation maps unless cached: a copy of ``policy`` holding it,
    its mean squared error by DAgger round, its directory's name, its seed and its score.
    The population fits each candidate as a node of its own (``rl.graph``)."""
    from .evaluate import clone_score

    tr = spec.training
    k = tr.clone_candidates(level)
    episodes = tr.bc_candidate_episodes
    seed = tr.seed * k + i
    cspec = spec.model_copy(update={"training": tr.model_copy(update={"seed": seed})})
    cand = copy.deepcopy(policy)
    mse = fit_clone(cspec, level, cand, root)
    d = clone_dir(cspec, level, cand, root)
    # on this seed's validation maps, the same for every candidate
    score_file = d / f"val-seed{tr.seed}-episodes{episodes}.json"
    if score_file.is_file():
        score = json.loads(score_file.read_text())
    else:
        score = clone_score(spec, level, cand, episodes, tr.seed)
        atomic_write_text(score_file, json.dumps(score))
    log.info("clone candidate %s (seed %d): success %.3f, collision %.3f", d.name, seed,
             score["success"], score["collision"])  # fmt: skip
    return cand, mse, d.name, seed, score


def fit_clone(spec: Spec, level: int, policy: Policy, root: Path) -> list[float]:
    """Load the level's cached clone of ``spec`` into the policy, fitting and caching it
    first if there is none; returns its mean squared error by DAgger round."""
    tr = spec.training
    d = clone_dir(spec, level, policy, root)
    # what cloning fits: the normaliser and the actor's mean; the policy keeps its own log_std
    keep = ("norm.", "actor.mean.")
    if not (d / "bc.json").is_file():
        # the fit starts from the actor a Trainer of the clone's seed starts with, whatever
        # policy it is loaded into: a candidate of another seed's base is that seed's clone
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(tr.seed)
            start = Policy(policy.algo, policy.obs_dim, policy.n_agents, policy.hidden,
                           policy.conditioned, tr.ppo.init_log_std)  # fmt: skip
        samples = tr.clone_samples(policy.conditioned, level)
        mse = behaviour_clone(
            spec, level, start, samples, tr.bc_epochs, seed=tr.seed,
            num_envs=min(tr.num_envs, 256), rounds=tr.bc_rounds,
            over_accel_weight=tr.over_accel_weight(level), lr_schedule=tr.bc_lr_schedule,
        )  # fmt: skip
        state = {k: v for k, v in start.state_dict().items() if k.startswith(keep)}
        with atomic_dir(d) as tmp:
            save_state(state, tmp / "actor.pt", d / "actor.pt")
            record = {"actor.pt": file_record(tmp / "actor.pt")}
            doc = {"mse": mse, "samples": samples, RECORD_KEY: record}
            (tmp / "bc.json").write_text(json.dumps(doc))
    check_recorded(d / "actor.pt", d / "bc.json")
    state = load_state(d / "actor.pt")
    policy.load_state_dict({k: v for k, v in state.items() if k.startswith(keep)}, strict=False)
    return json.loads((d / "bc.json").read_text())["mse"]
