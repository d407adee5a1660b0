"""Physical-state decoding (the paper's appendix figures): the state probe applied to z and z~
along one segment, the decoded configurations set in the simulator and rendered.

A probe decodes only the configuration (``probe_state``); ``to_full_state`` makes a full
simulator state of it by starting from the dataset's full state of the same row and overwriting
the entries that the probe state stands for (velocities and, for Cube, the solver warm start are
the row's own; they do not change a rendered frame).

The strip has three rows over the segment's path points t, t + fs, ..., u:

1. the dataset frames (grey border);
2. decoded from the encoded z of every point (black border);
3. decoded along the constructed path: z at the endpoints (black), z~ at the interior (green).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from envs import make_env

GREY, BLACK, GREEN = (170, 170, 170), (0, 0, 0), (40, 170, 60)


def to_full_state(env_name: str, probe: np.ndarray, base: np.ndarray, *, env=None,
                  ref_states: np.ndarray | None = None) -> np.ndarray:
    """A full simulator state whose configuration is the decoded ``probe`` state.

    ``base`` is the dataset's full state of the row; its configuration entries are replaced:

    - pusht: state[:5] = (agent xy, block xy, block angle) (set_state wraps the angle);
    - tworoom: the state is the agent position (clipped to the arena's range of centres when
      ``env`` is given);
    - reacher: qpos = state[:2] = the two joint angles;
    - cube (needs ``env`` for the joint addresses): the 6 arm joints, the gripper driver joint,
      the cube position and quaternion (normalised) in qpos. The gripper's other hinges follow
      the driver through equality constraints that setting qpos does not solve; they are copied
      from the ``ref_states`` row (dataset full states) whose driver angle is nearest to the
      decoded one, else from ``base``.
    """
    p = np.asarray(probe, np.float64).reshape(-1)
    full = np.array(base, np.float64).reshape(-1).copy()
    if env_name == "pusht":
        full[:5] = p[:5]
    elif env_name == "tworoom":
        full[:2] = p[:2]
        if env is not None:
            full[:2] = np.clip(full[:2], *env.bounds)
    elif env_name == "reacher":
        full[:2] = p[:2]
    elif env_name == "cube":
        if env is None:
            raise ValueError("cube: to_full_state needs the env (joint addresses)")
        nq = env.model.nq
        arm, grip, cube = np.asarray(env._arm_qadr), int(env._grip_qadr), int(env._cube_qadr)
        if ref_states is not None and len(ref_states):
            hinges = np.setdiff1d(np.arange(nq), np.concatenate([arm, np.arange(cube, cube + 7)]))
            j = int(np.argmin(np.abs(ref_states[:, grip] - p[6])))
            full[hinges] = ref_states[j, hinges]
        full[arm] = p[:6]
        full[grip] = p[6]
        full[cube: cube + 3] = p[7:10]
        q = p[10:14]
        norm = np.linalg.norm(q)
        full[cube + 3: cube + 7] = q / norm if norm > 1e-8 else (1.0, 0.0, 0.0, 0.0)
    else:
        raise ValueError(f"unknown env {env_name!r}")
    return full


def choose_segment(feats, probe_state: np.ndarray, episode: np.ndarray,
                   episodes: np.ndarray) -> int:
    """The segment (anchored in ``episodes``) whose probe state moves most from t to u, in units
    of the dataset's per-dimension std; -1 if there is none."""
    ix = feats.index
    if len(ix.segments) == 0:
        return -1
    start, end = ix.rows[ix.segments[:, 0]], ix.rows[ix.segments[:, -1]]
    cand = np.flatnonzero(np.isin(episode[start], episodes))
    if len(cand) == 0:
        cand = np.arange(len(ix.segments))
    std = probe_state.std(0) + 1e-8
    move = np.linalg.norm((probe_state[end[cand]] - probe_state[start[cand]]) / std, axis=1)
    return int(cand[int(np.argmax(move))])


def compose(rows: list[list[tuple[np.ndarray, tuple[int, int, int]]]], path: Path) -> Path:
    """Tiles (image, border colour) in rows on a white canvas, upscaled to ~96 px a tile."""
    from PIL import Image

    res = rows[0][0][0].shape[0]
    pad = max(2, res // 16)
    cols = max(len(r) for r in rows)
    tile, gap = res + 2 * pad, max(1, pad // 2)
    canvas = np.full((tile * len(rows) + pad * (len(rows) - 1), (tile + gap) * cols - gap, 3),
                     255, np.uint8)
    for r, tiles in enumerate(rows):
        for c, (img, colour) in enumerate(tiles):
            y, x = r * (tile + pad), c * (tile + gap)
            canvas[y: y + tile, x: x + tile] = colour
            canvas[y + pad: y + pad + res, x + pad: x + pad + res] = img
    scale = max(1, 96 // res)
    im = Image.fromarray(canvas)
    if scale > 1:
        im = im.resize((im.width * scale, im.height * scale), Image.NEAREST)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    im.save(tmp)
    tmp.replace(path)
    return path


def decode_strip(env_name: str, ds, feats, state_probe, episodes: np.ndarray, path: Path,
                 segment_id: int | None = None) -> dict:
    """Render the decoding strip of one segment (default: ``choose_segment`` over
    ``episodes``, the validation episodes) to ``path``; return what was drawn."""
    m = choose_segment(feats, ds.probe_state, ds.episode, episodes) if segment_id is None \
        else int(segment_id)
    if m < 0:
        return {"segment": -1}
    ix = feats.index
    L = ix.segment
    seg = ix.segments[m]  # (L+1,) feature indices
    rows = ix.rows[seg]
    from_z = state_probe.predict(feats.z[seg])  # (L+1, Q)
    from_path = from_z.copy()
    from_path[1:-1] = state_probe.predict(feats.ztilde[m])  # (L-1, Q)
    env = make_env(env_name, resolution=ds.resolution, **ds.env_kwargs)
    ref = ds.state if env_name == "cube" else None
    try:
        def render(pred: np.ndarray) -> list[np.ndarray]:
            out = []
            for r, p in zip(rows, pred):
                env.set_state(to_full_state(env_name, p, ds.state[r], env=env, ref_states=ref))
                out.append(env.render().copy())
            return out

        img_z, img_path = render(from_z), render(from_path)
    finally:
        env.close()
    if ds.has_frames:
        truth = ds.pixels(rows)
    else:  # a render-free dataset: the true states drawn the same way
        env = make_env(env_name, resolution=ds.resolution, **ds.env_kwargs)
        try:
            truth = []
            for r in rows:
                env.set_state(ds.state[r])
                truth.append(env.render().copy())
        finally:
            env.close()
    compose([
        [(f, GREY) for f in truth],
        [(f, BLACK) for f in img_z],
        [(f, BLACK if i in (0, L) else GREEN) for i, f in enumerate(img_path)],
    ], path)
    return {"segment": m, "rows": rows.tolist(), "episode": int(ds.episode[rows[0]]),
            "true": ds.probe_state[rows].tolist(), "from_z": from_z.tolist(),
            "from_path": from_path.tolist()}
