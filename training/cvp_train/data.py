"""Demonstration dataset: scripted expert demos for the IND pairs only (start_i -> goal_i)."""

from __future__ import annotations

import dataclasses

import numpy as np

from . import world


@dataclasses.dataclass
class Dataset:
    frames: np.ndarray  # uint8 [F, H, W, 3] all frames of all demos, concatenated
    states: np.ndarray  # float32 [F, 6]
    actions: np.ndarray  # float32 [F, 8]; action k leads from frame k to k+1 (last of each demo unused)
    episode: np.ndarray  # int32 [F] demo index of each frame
    offsets: np.ndarray  # int64 [E+1] first frame of each demo
    pairs: list  # (i, j) per demo

    @property
    def num_demos(self) -> int:
        return len(self.offsets) - 1

    def windows(self, length: int) -> np.ndarray:
        """Start indices of all windows of `length` consecutive frames inside one demo."""
        starts = []
        for e in range(self.num_demos):
            a, b = int(self.offsets[e]), int(self.offsets[e + 1])
            starts.extend(range(a, b - length + 1))
        return np.asarray(starts, np.int64)

    def transitions(self) -> np.ndarray:
        """Indices k with k, k+1 in the same demo."""
        return self.windows(2)


def generate(demos_per_pair: int, seed: int, cfg: world.DemoConfig = world.DemoConfig()) -> Dataset:
    rng = np.random.default_rng(seed)
    frames, states, actions, episode, offsets, pairs = [], [], [], [], [0], []
    e = 0
    for _ in range(demos_per_pair):
        for i in range(world.N_CONFIGS):
            j = i  # IND only
            s, g = world.sample_task(rng, i, j)
            approach, closed, via = None, False, []
            u = rng.uniform() if cfg.approach_fraction > 0 or cfg.recovery_fraction > 0 else 1.0
            if u < cfg.approach_fraction + cfg.recovery_fraction:
                closed_at = s
                # where a push leaves the cube: up to approach_radius beyond the usual start poses
                while world.collides(s := world.sample_pose(rng, world.START_NOMINAL[i], world.POSE_RADIUS + cfg.approach_radius)):
                    pass
                if u < cfg.approach_fraction:
                    approach = world.approach_start(rng, s, cfg.approach_radius)
                else:  # the gripper closed on nothing at the usual start pose and went on
                    approach, via = world.recovery_start(rng, closed_at, cfg.gate_jitter)
                    closed = True
            offset = None
            if cfg.grasp_offset_fraction > 0 and rng.uniform() < cfg.grasp_offset_fraction:
                offset = world.grasp_offset(rng, cfg)
            fr, ac, st = world.expert_demo(rng, s, g, cfg, approach, closed, via, offset)
            frames.append(fr)
            states.append(np.stack([world.state_vector(x) for x in st]))
            actions.append(np.concatenate([ac, ac[-1:]], 0).astype(np.float32))
            episode.append(np.full(len(fr), e, np.int32))
            offsets.append(offsets[-1] + len(fr))
            pairs.append((i, j))
            e += 1
    return Dataset(
        np.concatenate(frames),
        np.concatenate(states),
        np.concatenate(actions),
        np.concatenate(episode),
        np.asarray(offsets, np.int64),
        pairs,
    )


def to_model_input(frames_u8: np.ndarray) -> np.ndarray:
    """uint8 [N,H,W,3] -> float32 [N,3,H,W] in [-1,1] (Cosmos convention 2x/255-1)."""
    x = frames_u8.astype(np.float32) * (2.0 / 255.0) - 1.0
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


def from_model_output(x: np.ndarray) -> np.ndarray:
    """float [N,3,H,W] in [-1,1] -> uint8 [N,H,W,3]."""
    y = (np.clip(x, -1.0, 1.0) + 1.0) * 127.5
    return np.rint(y).astype(np.uint8).transpose(0, 2, 3, 1)
