"""Every value is checked by one rule (torchrl_sc/configs/checks.py), once.

A public constructor that takes a value the config also checks gives the very error the
config gives for it (so its range cannot be a second copy that drifts), and no module but
checks.py writes the range of a rule's value."""

import ast
import dataclasses
import re
from pathlib import Path

import pytest
import torch

from torchrl_sc import (
    CriticFitness,
    DDPGAgent,
    ERLGeneticAlgorithm,
    GenerationControl,
    IndividualControl,
    Population,
    TD3Agent,
    TrainConfig,
    make_actor,
    make_critic,
    make_trainer,
)
from torchrl_sc.collectors.noise import GaussianNoise
from torchrl_sc.configs import checks
from torchrl_sc.configs.algorithms import ALGORITHMS
from torchrl_sc.configs.checks import RULES, ConfigError
from torchrl_sc.configs.presets import SUPPORTED_ENVS
from torchrl_sc.evolution.cem import SepCEM
from torchrl_sc.evolution.pderl import PDERLGeneticAlgorithm
from torchrl_sc.fitness.episodes import EpisodeFitness
from torchrl_sc.trainers.cemrl import CEMRLActorHook, CEMRLCriticStepper
from torchrl_sc.trainers.hooks import EvolutionHook, RLSyncHook
from torchrl_sc.trainers.hybrid import HybridTrainer, PrefetchReplayBufferTrainer
from torchrl_sc.trainers.reporting import TestEpisodesHook

OBS, ACT = 3, 1


def _pop(n):
    return Population.from_factory(lambda: make_actor(OBS, ACT), n)


def _critic():
    return make_critic(OBS, ACT)


# rule name -> (a bad value, the constructors that take it, each called with the value)
CONSTRUCTORS = {
    "pop_size": (
        1,
        [
            lambda v: SepCEM(torch.zeros(3), population_size=v),
            lambda v: EvolutionHook(_pop(v), ERLGeneticAlgorithm(0.3)),
            lambda v: ERLGeneticAlgorithm(0.3).step(_pop(v), torch.zeros(v)),
        ],
    ),
    "elite_fraction": (
        1.5,
        [lambda v: ERLGeneticAlgorithm(v), lambda v: PDERLGeneticAlgorithm(v, _critic())],
    ),
    "mutation_prob": (
        2.0,
        [
            lambda v: ERLGeneticAlgorithm(0.3, mutation_prob=v),
            lambda v: PDERLGeneticAlgorithm(0.3, _critic(), mutation_prob=v),
        ],
    ),
    "trials": (
        0,
        [
            lambda v: EpisodeFitness(None, _pop(2), trials=v),
        ],
    ),
    "sync_period": (0, [lambda v: RLSyncHook(_pop(2), make_actor(OBS, ACT), v)]),
    "test_episodes": (0, [lambda v: TestEpisodesHook(None, episodes=v)]),
    "eval_every": (0, [lambda v: TestEpisodesHook(None, every=v)]),
    "critic": ("wide", [lambda v: DDPGAgent(OBS, ACT, critic=v)]),
    "frames": (0, [lambda v: HybridTrainer(collector=None, total_frames=v)]),
    "updates_per_frame": (
        -1.0,
        [lambda v: HybridTrainer(collector=None, total_frames=10, updates_per_frame=v)],
    ),
    "learning_starts": (
        -1,
        [lambda v: HybridTrainer(collector=None, total_frames=10, learning_starts=v)],
    ),
    "batch_size": (
        0,
        [
            lambda v: CEMRLActorHook(_pop(4), None, None, 2, batch_size=v),
            lambda v: PrefetchReplayBufferTrainer(None, v),
        ],
    ),
    "sc.x": (1.0, [lambda v: GenerationControl(v)]),
    "sc.alpha": (0.0, [lambda v: IndividualControl(v)]),
    "sc.sigma": (-1.0, [lambda v: IndividualControl(1.0, v)]),
    "sc.k": (
        0,
        [
            lambda v: GenerationControl(k=v),
            lambda v: IndividualControl(k=v),
            lambda v: CriticFitness(_critic(), k=v),
        ],
    ),
    "sc.min_real_buffer": (-1, [lambda v: GenerationControl(min_real_buffer=v)]),
    "sc.perturb": ("some", [lambda v: IndividualControl(perturb=v)]),
    "pderl.distill_epochs": (0, [lambda v: PDERLGeneticAlgorithm(0.3, _critic(), distillation_epochs=v)]),
    "pderl.distill_batch": (0, [lambda v: PDERLGeneticAlgorithm(0.3, _critic(), crossover_batch_size=v)]),
    "pderl.mutation_batch": (0, [lambda v: PDERLGeneticAlgorithm(0.3, _critic(), mutation_batch_size=v)]),
    "pderl.distill_lr": (0.0, [lambda v: PDERLGeneticAlgorithm(0.3, _critic(), genetic_actor_lr=v)]),
    "pderl.mutation_mag": (-1.0, [lambda v: PDERLGeneticAlgorithm(0.3, _critic(), mutation_magnitude=v)]),
    "pderl.pairing": ("slot", [lambda v: PDERLGeneticAlgorithm(0.3, _critic(), pairing=v)]),
    "cem.sigma_init": (0.0, [lambda v: SepCEM(torch.zeros(3), sigma_init=v)]),
    "cem.damp": (-1.0, [lambda v: SepCEM(torch.zeros(3), damp=v)]),
    "cem.damp_limit": (0.0, [lambda v: SepCEM(torch.zeros(3), damp_limit=v)]),
    "td3.policy_noise": (-1.0, [lambda v: TD3Agent(OBS, ACT, policy_noise=v)]),
    "td3.noise_clip": (-1.0, [lambda v: TD3Agent(OBS, ACT, noise_clip=v)]),
    "td3.policy_delay": (0, [lambda v: TD3Agent(OBS, ACT, policy_delay=v)]),
    "td3.explore_sigma": (-1.0, [lambda v: GaussianNoise(ACT, sigma=v)]),
}
for _name in ("actor_lr", "critic_lr", "gamma", "tau"):
    CONSTRUCTORS[_name] = (
        0.0,
        [lambda v, n=_name: DDPGAgent(OBS, ACT, **{n: v}), lambda v, n=_name: TD3Agent(OBS, ACT, **{n: v})],
    )
# values whose range depends on the population size (10 in the config's default)
RELATIONAL = {
    "cem.parents": (
        100,
        [lambda v: SepCEM(torch.zeros(3), population_size=10, parents=v)],
    ),
    "cem.grad_actors": (
        10,
        [
            lambda v: SepCEM(torch.zeros(3), population_size=10, gradient_slots=v),
            lambda v: CEMRLCriticStepper(None, _pop(10), v),
            lambda v: CEMRLActorHook(_pop(10), None, None, v),
        ],
    ),
    "sc.alpha": (0.05, [lambda v: IndividualControl(v).num_candidates(10)]),
}
ALGO = {"pderl": "pderl", "cem": "cemrl", "td3": "td3"}  # whose rules apply; else serl-i


def _config_error(name, value):
    group, _, leaf = name.rpartition(".")
    algo = ALGO.get(group, "serl-i")
    if group:
        cfg = TrainConfig(algo=algo)
        cfg = dataclasses.replace(cfg, **{group: dataclasses.replace(getattr(cfg, group), **{leaf: value})})
    else:
        cfg = TrainConfig(algo=algo, **{leaf: value})
    with pytest.raises(ConfigError) as err:
        cfg.validate()
    return str(err.value)


def _cases(table):
    return [
        pytest.param(name, value, make, id=f"{name}-{i}")
        for name, (value, makers) in table.items()
        for i, make in enumerate(makers)
    ]


@pytest.mark.parametrize("name, value, make", _cases(CONSTRUCTORS))
def test_a_constructor_gives_the_configs_error_for_the_same_value(name, value, make):
    expected = _config_error(name, value)
    assert expected == RULES[name].message(value)  # the config checks it with the rule
    with pytest.raises(ValueError) as err:
        make(value)
    assert str(err.value) == expected  # and so does the constructor, before any work


@pytest.mark.parametrize("name, value, make", _cases(RELATIONAL))
def test_a_range_that_depends_on_the_population_size_is_the_configs_too(name, value, make):
    expected = _config_error(name, value)
    with pytest.raises(ValueError) as err:
        make(value)
    assert str(err.value) == expected


def test_every_rule_a_constructor_shares_is_covered():
    # a config value checked by a constructor must be in CONSTRUCTORS: this list is what
    # the test above pins (add the new rule there when a constructor starts taking one)
    assert set(CONSTRUCTORS) <= set(RULES)


# the names a constructor gives a config value, besides the config's own leaf names
ALIASES = {
    "population_size",
    "gradient_slots",
    "mutation_magnitude",
    "genetic_actor_lr",
    "distillation_epochs",
    "crossover_batch_size",
    "mutation_batch_size",
    "period",
    "episodes",
}
RANGE = re.compile(r"^([\w.]+):? must be (?:an integer|a number|in [\[(]|[<>]=?|one of)")
ROOT = Path(__file__).resolve().parent.parent / "torchrl_sc"
# another command's option of that name (``torchrl-sc evaluate``)
ELSEWHERE = {("evaluate.py", "episodes")}


def _messages(path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.JoinedStr):
            text = "".join(v.value if isinstance(v, ast.Constant) else "{}" for v in node.values)
            yield text
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            yield node.value


def test_no_module_but_checks_writes_the_range_of_a_rules_value():
    names = {name.rpartition(".")[2] for name in RULES} | ALIASES
    found = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel == "configs/checks.py" or "_csrc" in rel:
            continue
        for text in _messages(path):
            match = RANGE.match(text)
            if match and match.group(1).rpartition(".")[2] in names and (rel, match.group(1)) not in ELSEWHERE:
                found.append(f"{rel}: {text!r}")
    assert not found, "a range written outside torchrl_sc/configs/checks.py:\n" + "\n".join(found)


def test_rule_messages_name_the_value_and_the_range():
    for name, rule in RULES.items():
        assert rule.message(-7) == f"{name}: must be {rule.accepted}, got -7"
    with pytest.raises(ConfigError, match=r"^cem\.parents: must be an integer in \[1, pop_size=4\], got 5$"):
        checks.check_parents(5, 4)


def test_the_config_walks_once_and_the_library_path_checks_nothing_again(monkeypatch):
    """A validated config is not walked again (validate() is a no-op on it), and building
    every algorithm's trainer from it runs no rule: the constructors on the library's own
    path pass the config's values through (checks.validated_by_config)."""
    configs = [TrainConfig(algo=a, frames=200, pop_size=4, progress_bar=False).validate() for a in ALGORITHMS]
    assert all(c.validated for c in configs)

    def checked_again(rule, value):
        raise AssertionError(f"{rule.name} checked again ({value!r})")

    monkeypatch.setattr(checks.Rule, "check", checked_again)
    for cfg in configs:
        assert cfg.validate() is cfg
        trainer = make_trainer(cfg)
        assert trainer.config.algo == cfg.algo and trainer.config.validated
        trainer.shutdown()


def test_a_changed_or_copied_config_is_validated_again():
    cfg = TrainConfig(frames=200, progress_bar=False).validate()
    copy = dataclasses.replace(cfg, pop_size=1)
    assert cfg.validated and not copy.validated
    with pytest.raises(ConfigError, match=r"^pop_size: must be an integer >= 2, got 1$"):
        make_trainer(copy)
    cfg.pop_size = 1  # a field changed after validate()
    assert not cfg.validated
    with pytest.raises(ConfigError, match=r"^pop_size: must be an integer >= 2, got 1$"):
        make_trainer(cfg)


def test_parts_built_by_hand_still_check_and_relations_pass_through_only_inside_the_build():
    with pytest.raises(ConfigError, match=r"^elite_fraction: "):
        ERLGeneticAlgorithm(elite_fraction=2.0)
    with pytest.raises(ConfigError, match=r"^cem.parents: "):
        checks.check_parents(9, 4)
    with checks.validated_by_config():
        assert checks.check_parents(9, 4) == 9 and checks.check("pop_size", 1) == 1
    with pytest.raises(ConfigError, match=r"^cem.parents: "):
        checks.check_parents(9, 4)


@pytest.mark.parametrize("algo", list(ALGORITHMS))
def test_the_presets_a_validated_config_resolves_to_are_valid(algo):
    """resolved() keeps a validated config validated: the presets it fills in pass the rules."""
    for env in SUPPORTED_ENVS:
        resolved = TrainConfig(algo=algo, env=env, progress_bar=False).validate().resolved()
        assert resolved.validated
        dataclasses.replace(resolved).validate()  # an unmarked copy, walked: no error
