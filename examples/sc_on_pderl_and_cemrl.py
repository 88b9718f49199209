"""The same SC controls on the three hybrid families, without changing them.

SC is a hook: ``control.register(trainer)`` turns ERL into SERL, PDERL into SPDERL and
CEM-RL into SCEM-RL. This script builds each family's trainer, attaches a control, runs a
short budget on Hopper-v5 and prints what the control did. Run it with

    python examples/sc_on_pderl_and_cemrl.py                 # IC on PDERL and CEM-RL, ~2k frames each
    python examples/sc_on_pderl_and_cemrl.py --generation    # GC instead
"""

import sys

import torch

from torchrl_sc import GenerationControl, IndividualControl, make_cemrl_trainer, make_pderl_trainer


def short(make):
    # a small, fast budget: 4 actors, one episode each, few updates per frame
    return make(
        env="Hopper-v5",
        frames=2_000,
        pop_size=4,
        trials=1,
        batch_size=64,
        learning_starts=500,
        updates_per_frame=0.5,
        test_episodes=2,
        progress_bar=False,
    )


def main(argv: list[str]) -> None:
    torch.set_num_threads(1)
    generation = "--generation" in argv
    for name, make in (("PDERL", make_pderl_trainer), ("CEM-RL", make_cemrl_trainer)):
        trainer = short(make)
        if generation:
            control = GenerationControl(x=0.6, min_real_buffer=500, seed=0)
        else:
            # CEM-RL: candidates sampled from the CEM distribution; PDERL: around the RL actor
            candidates = "distribution" if name == "CEM-RL" else "rl"
            control = IndividualControl(alpha=1.0, sigma=0.01, candidates=candidates, min_real_buffer=500, seed=0)
        control.register(trainer)
        trainer.train()
        print(
            f"S{name}-{'G' if generation else 'I'}: {trainer.generation} generations, "
            f"{trainer.collected_frames} frames, surrogate generations {control.surrogate_generations}, "
            f"preselections {getattr(control, 'preselections', 0)}, last Spearman {control.last_spearman:.2f}, "
            f"final score {trainer.test_hook.final_score:.1f}"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
