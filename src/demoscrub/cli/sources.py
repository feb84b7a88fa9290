"""Loading the training and reference sets from any supported layout, and writing what ``clean``
decided back in the form of that layout (shell code shared by the core commands)."""

from __future__ import annotations

import glob
from dataclasses import dataclass
from pathlib import Path

import click
import numpy as np

from demoscrub.cli.options import comma_list
from demoscrub.data.demoset import DemoSet
from demoscrub.errors import DemoscrubError


def key_options(f):
    """The state and action keys of an episodic data set."""
    f = click.option(
        "--obs-keys",
        metavar="KEYS",
        help="Observation keys forming the state, comma-separated (robomimic: "
        "required, e.g. robot0_eef_pos,robot0_gripper_qpos; LeRobot: default "
        "observation.state).",
    )(f)
    return click.option(
        "--action-key", metavar="KEY", help="Action key (robomimic 'actions', LeRobot 'action')."
    )(f)


def dataset_options(f):
    """Options for episodic data sets (robomimic HDF5, LeRobot folders, Minari)."""
    f = key_options(f)
    f = click.option(
        "--train-mask",
        metavar="KEY",
        help="robomimic filter key (mask/KEY) selecting the training demos.",
    )(f)
    f = click.option(
        "--ref-mask",
        metavar="KEY",
        help="robomimic filter key selecting the reference demos (REF may then be "
        "omitted), e.g. --train-mask worse_okay --ref-mask better.",
    )(f)
    f = click.option(
        "--train-episodes",
        metavar="LIST",
        help="Episodes forming the training set (comma-separated indices or names).",
    )(f)
    f = click.option(
        "--ref-episodes",
        metavar="LIST",
        help="Episodes forming the reference set, from the same data set as TRAIN "
        "when REF is omitted.",
    )(f)
    return f


@dataclass
class Sets:
    train: DemoSet
    reference: DemoSet
    fmt: str
    train_path: str


def _episode_list(value: str | None, fmt: str) -> list | None:
    if value is None:
        return None
    items = comma_list(value)
    if fmt in ("lerobot", "minari"):
        try:
            return [int(v) for v in items]
        except ValueError as exc:
            raise DemoscrubError(
                f"episode lists of {fmt} data sets are integers, got {value!r}"
            ) from exc
    return items


def _check_keys(path, fmt, state_cols, action_cols, obs_keys, action_key, masks) -> tuple:
    """The column selection for ``fmt``: --state-cols/--action-cols for tables, --obs-keys/
    --action-key for data sets."""
    if fmt == "table":
        if obs_keys or action_key or any(masks):
            raise DemoscrubError(
                f"{path}: --obs-keys/--action-key/--*-mask apply to robomimic, LeRobot and "
                "Minari data sets; for tables use --state-cols/--action-cols"
            )
        return state_cols, action_cols
    if state_cols or action_cols:
        raise DemoscrubError(
            f"{path} is a {fmt} data set: use --obs-keys/--action-key, "
            "not --state-cols/--action-cols"
        )
    return obs_keys, action_key


def load_set(
    path,
    *,
    state_cols=None,
    action_cols=None,
    obs_keys=None,
    action_key=None,
    mask=None,
    episodes=None,
) -> DemoSet:
    """One demonstration set from a table or an episodic data set (``train``, ``evaluate``)."""
    from demoscrub.data.episodic import detect_format, read_episodic

    if not Path(path).exists():
        raise DemoscrubError(f"{path}: no such file or folder")
    fmt = detect_format(path)
    keys, action = _check_keys(path, fmt, state_cols, action_cols, obs_keys, action_key, [mask])
    return read_episodic(
        path, obs_keys=keys, action_key=action, mask=mask, episodes=_episode_list(episodes, fmt)
    )


def load_sets(
    train_path,
    ref_path,
    *,
    state_cols=None,
    action_cols=None,
    obs_keys=None,
    action_key=None,
    train_mask=None,
    ref_mask=None,
    train_episodes=None,
    ref_episodes=None,
) -> Sets:
    """The training set and the reference set, from tables or episodic data sets; the reference
    set's columns matched to the training set's by name."""
    from demoscrub.data.episodic import detect_format, read_episodic

    if not Path(train_path).exists():
        raise DemoscrubError(f"{train_path}: no such file or folder")
    fmt = detect_format(train_path)
    obs_keys, action_key = _check_keys(
        train_path, fmt, state_cols, action_cols, obs_keys, action_key, [train_mask, ref_mask]
    )
    ref_source = ref_path or train_path
    if ref_path is None and ref_mask is None and ref_episodes is None:
        raise DemoscrubError(
            "no reference set: give REF, or --ref-mask / --ref-episodes to take it "
            f"from {train_path}"
        )
    ref_fmt = detect_format(ref_source)
    train = read_episodic(
        train_path,
        obs_keys=obs_keys,
        action_key=action_key,
        mask=train_mask,
        episodes=_episode_list(train_episodes, fmt),
    )
    ref_keys, ref_action = obs_keys, action_key
    if ref_fmt == "table" and fmt != "table":
        # A reference table for an episodic data set holds the data set's own column names
        # (e.g. state[0], action[2]): matched exactly, as every set is matched, by name.
        ref_keys = [glob.escape(n) for n in train.state_names]
        ref_action = [glob.escape(n) for n in train.action_names]
    reference = read_episodic(
        ref_source,
        obs_keys=ref_keys,
        action_key=ref_action,
        mask=ref_mask,
        episodes=_episode_list(ref_episodes, ref_fmt),
    )
    if ref_path is None and train.ids is not None and reference.ids is not None:
        shared = np.intersect1d(train.ids.astype(str), reference.ids.astype(str))
        if shared.size:
            raise DemoscrubError(
                f"{train_path}: the training and reference selections share {shared.size} "
                f"demonstrations (e.g. {shared[0]}); they must be disjoint"
            )
    reference = train.check_compatible(reference)
    return Sets(train, reference, fmt, str(train_path))
