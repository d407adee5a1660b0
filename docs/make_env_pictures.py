"""Render the README's pictures: for each env, a start frame beside its goal (25 steps later
under the env's data policy). Regenerate with: python docs/make_env_pictures.py"""



from pathlib import Path

import numpy as np
from PIL import Image

from envs import ENVS, make_env, make_policy

OUT = Path(__file__).parent / "img"


def main(res: int = 128, offset: int = 25) -> None:
    OUT.mkdir(exist_ok=True)
    for name in ENVS:
        env, policy = make_env(name, resolution=res), make_policy(name)
        rng = np.random.default_rng(3)
        env.reset(seed=3)
        policy.reset(env, rng)
        for _ in range(10):
            env.step(policy(env, rng))
        start = env.render().copy()
        for _ in range(offset):
            env.step(policy(env, rng))
        goal = env.render().copy()
        pad = np.full((res, 6, 3), 255, np.uint8)
        Image.fromarray(np.concatenate([start, pad, goal], 1)).save(OUT / f"{name}.png")
        env.close()
        print("wrote", OUT / f"{name}.png")


if __name__ == "__main__":
    main()
