"""The communication baselines MECA-DRL-CommC / CommD: shapes, what each reads and who talks to whom, the
decentralized ONNX runner against torch, `meca eval`'s hook and a tiny trainer run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from onboard import spec
from onboard.observation import build_observations
from sim.comm_policy import (
    CommModel,
    comm_observations,
    global_observations,
    is_comm_model,
    neighbour_mask,
    team_view,
)
from sim.vecenv import VecEnv
from training.checkpoint import save_checkpoint
from training.comm_actor import CommActor, SetLSTM, comm_adjacency
from training.comm_export import part_paths, random_team_state, runner_team_outputs, torch_team_outputs
from training.config import DaggerConfig, StageConfig, TrainConfig
from training.export import export_checkpoint
from training.networks import Actor, ActorConfig

ARCHS = ("commc", "commd")
VIEWS = {"commc": "global", "commd": "local"}
PADS = {"robots": 5, "targets": 2, "obstacles": 2}


def make_actor(arch: str, seed: int = 0, **kw) -> CommActor:
    """A comm actor with weights spread wider than at init, so that its logits are O(1) and differences show."""
    torch.manual_seed(seed)
    actor = Actor(ActorConfig(hidden=16, arch=arch, **kw))
    with torch.no_grad():
        for p in actor.parameters():
            p.normal_(0.0, 0.4)
    return actor.eval()


def logits_of(actor: CommActor, rows: dict[str, np.ndarray]) -> torch.Tensor:
    with torch.no_grad():
        return actor({k: torch.from_numpy(v) for k, v in rows.items()})


def world(robots, targets, obstacles, seed: int = 0) -> dict[str, np.ndarray]:
    """World arrays of one episode (batch 1) from position lists, random small velocities."""
    rng = np.random.default_rng(seed)
    rp, tp, op = (np.asarray(x, np.float64)[None] for x in (robots, targets, obstacles))
    return {
        "robot_pos": rp,
        "robot_vel": rng.uniform(-0.3, 0.3, rp.shape),
        "target_pos": tp,
        "target_vel": rng.uniform(-0.3, 0.3, tp.shape),
        "obstacle_pos": op,
    }


def rows_of(w: dict[str, np.ndarray], view: str) -> dict[str, np.ndarray]:
    n, k, l = (w[key].shape[1] for key in ("robot_pos", "target_pos", "obstacle_pos"))
    return comm_observations(*w.values(), (n - 1, k, l), view)


@pytest.mark.parametrize("arch", ARCHS)
def test_shapes_and_the_actor_interface(arch):
    actor = make_actor(arch)
    assert isinstance(actor, CommActor) and actor.config.arch == arch
    env = VecEnv(3, 6, 2, 2, seed=1, comm_view=VIEWS[arch])
    obs = env.reset()
    assert obs["ego"].shape == (3, 6, 6, 4) and obs["robots"].shape == (3, 6, 6, 5, 4)
    out = actor.outputs({k: torch.from_numpy(v) for k, v in obs.items()})
    assert out.logits.shape == (3, 6, spec.N_ACTIONS) and out.embedding.shape == (3, 6, 16)
    assert out.predicted_targets is None and torch.isfinite(out.logits).all()
    flat = {k: torch.from_numpy(v.reshape(18, *v.shape[2:])) for k, v in obs.items()}
    torch.testing.assert_close(actor(flat).reshape(3, 6, -1), out.logits)
    assert list(actor.movement_parameters()) == []
    assert len(list(actor.policy_parameters())) == len(list(actor.parameters()))
    with pytest.raises(ValueError, match="no target movement model"):
        actor.predict_targets(flat)
    # the env steps and auto-resets with team rows
    obs2, _, _, info = env.step(np.zeros((3, 6), np.int64))
    assert obs2["targets"].shape == (3, 6, 6, 2, 4) and info["final_obs"]["ego"].shape == (3, 6, 6, 4)


def test_configs_accept_the_comm_archs_and_keep_comm_fields_to_them():
    assert TrainConfig(arch="commc").arch == "commc" and TrainConfig(arch="commd").arch == "commd"
    with pytest.raises(ValueError, match="arch"):
        TrainConfig(arch="comm")
    cfg = ActorConfig(arch="commd", comm_rounds=3, comm_set_order="nearest_first")
    assert ActorConfig.from_dict(cfg.to_dict()) == cfg
    assert "comm_rounds" not in ActorConfig(arch="rg").to_dict()  # other archs' dicts read as before
    with pytest.raises(ValueError, match="comm_rounds"):
        ActorConfig(arch="rg", comm_rounds=3)
    with pytest.raises(ValueError, match="comm_set_order"):
        ActorConfig(arch="commc", comm_set_order="random")
    assert type(Actor(ActorConfig(arch="hrg", hidden=8))) is Actor


def test_global_observations_are_the_local_ones_when_everything_is_within_d_o():
    w = random_team_state(4, PADS, seed=2, side_m=1.0)  # every distance < 1.5 m
    pads = (5, 2, 2)
    local = build_observations(*w.values(), pads)
    glob = global_observations(*w.values(), pads)
    for key in spec.OBS_KEYS:
        np.testing.assert_array_equal(glob[key], local[key], err_msg=key)
    far = random_team_state(4, PADS, seed=2, side_m=6.0)
    assert global_observations(*far.values(), pads)["targets_mask"].all()
    assert not build_observations(*far.values(), pads)["targets_mask"].all()


def test_team_rows_put_the_robot_first_then_the_others_by_distance():
    w = world([[0.0, 0.0], [1.0, 0.0], [0.3, 0.0]], [[0.0, 0.5]], [[2.0, 2.0]])
    obs = build_observations(*w.values(), (2, 1, 1))
    rows = team_view(obs, 4)
    assert rows["ego"].shape == (1, 3, 4, 4)
    np.testing.assert_array_equal(rows["ego"][0, 0, :3], obs["ego"][0, [0, 2, 1]])
    np.testing.assert_array_equal(rows["ego"][0, 1, :3], obs["ego"][0, [1, 2, 0]])
    assert not rows["ego"][0, :, 3].any() and not rows["robots_mask"][0, :, 3].any()  # padded member


@pytest.mark.parametrize("kind", ["targets", "obstacles"])
def test_commd_ignores_an_entity_beyond_d_o_that_commc_reads(kind):
    robots = [[0.0, 0.0], [0.4, 0.0], [0.0, 0.4], [0.4, 0.4]]
    near, far_a, far_b = [[0.2, 0.9]], [[2.8, 0.2]], [[2.5, -1.5]]  # far ones: > 2 m from every robot
    positions = {"targets": (near + far_a, near + far_b), "obstacles": (near + far_a, near + far_b)}
    other = near + [[-0.5, 0.2]]
    changed = {}
    for arch in ARCHS:
        actor = make_actor(arch)
        outs = []
        for moved in positions[kind]:
            w = world(robots, moved if kind == "targets" else other, moved if kind == "obstacles" else other)
            outs.append(logits_of(actor, rows_of(w, VIEWS[arch])))
        changed[arch] = float((outs[0] - outs[1]).abs().max())
    assert changed["commd"] == 0.0
    assert changed["commc"] > 1e-3


def test_commd_messages_come_only_from_robots_within_d_o():
    # robot 0 -- 0.5 m -- robot 1 -- 1.2 m -- robot 2 (1.7 m from robot 0); robot 3 far from everyone
    robots = [[0.0, 0.0], [0.5, 0.0], [1.7, 0.0], [-3.0, 3.0]]
    targets = [[0.2, 0.3]]
    w = [world(robots, targets, [[3.2, dy]]) for dy in (0.0, 0.4)]  # an obstacle only robot 2 sees
    rows = [rows_of(x, "local") for x in w]
    for key in spec.OBS_KEYS:  # robots 0, 1 and 3 observe exactly the same in both worlds
        np.testing.assert_array_equal(rows[0][key][0, [0, 1, 3], 0], rows[1][key][0, [0, 1, 3], 0])
    assert not np.array_equal(rows[0]["obstacles"][0, 2, 0], rows[1]["obstacles"][0, 2, 0])
    obs = build_observations(*w[0].values(), (3, 1, 1))
    adj = neighbour_mask(obs["ego"][0], obs["robots_mask"][0], local=True)
    want = np.zeros((4, 4), bool)
    want[0, 1] = want[1, 0] = want[1, 2] = want[2, 1] = True
    np.testing.assert_array_equal(adj, want)
    assert neighbour_mask(obs["ego"][0], obs["robots_mask"][0], local=False)[:3, :3].sum() == 6
    team = {k: torch.from_numpy(v) for k, v in rows[0].items()}
    adj_rows = comm_adjacency(team["ego"], team["robots_mask"], local=True)[0]  # (N, T, T), member order
    assert adj_rows[0, 0].tolist() == [False, True, False, False]  # robot 0 hears robot 1 only

    def diff(rounds: int) -> np.ndarray:
        actor = make_actor("commd", comm_rounds=rounds)
        a, b = (logits_of(actor, r)[0] for r in rows)
        return (a - b).abs().amax(-1).numpy()

    one, two = diff(1), diff(2)
    assert one[0] == 0.0 and one[3] == 0.0  # robot 2 is not robot 0's neighbour: one round never reaches it
    assert one[1] > 1e-3 and one[2] > 1e-3  # robot 1 hears robot 2
    assert two[0] > 1e-3 and two[3] == 0.0  # two rounds: robot 1 relays what robot 2 sees


def test_set_lstm_reads_the_visible_entities_whatever_their_slots_hold_or_order():
    torch.manual_seed(0)
    lstm = SetLSTM(2, 8, nearest_last=True).eval()
    x = torch.randn(5, 4, 2)
    mask = torch.tensor(
        [[1, 1, 0, 0], [1, 0, 1, 1], [0, 0, 0, 0], [1, 1, 1, 1], [0, 1, 0, 0]], dtype=torch.bool
    )
    with torch.no_grad():
        base = lstm(x, mask)
        noisy = lstm(torch.where(mask.unsqueeze(-1), x, torch.full_like(x, float("nan"))), mask)
        perm = torch.tensor([2, 0, 3, 1])
        shuffled = lstm(x[:, perm], mask[:, perm])
    torch.testing.assert_close(noisy, base)
    torch.testing.assert_close(shuffled, base)
    assert (base[2] == 0).all() and (base[0] != 0).any()
    first = SetLSTM(2, 8, nearest_last=False).eval()
    first.load_state_dict(lstm.state_dict())
    with torch.no_grad():
        assert not torch.allclose(first(x, mask)[3], base[3])  # the order is read


def test_set_lstm_of_a_batch_that_sees_every_slot_is_that_of_the_masked_computation():
    """Every slot visible (CommC rows cut to their entities) reads the LSTM's last state; the same rows with
    one more, masked, slot take the masked computation: the outputs and gradients agree."""
    torch.manual_seed(1)
    lstm = SetLSTM(2, 8, nearest_last=True)
    x = torch.randn(6, 3, 2, requires_grad=True)
    junk = torch.randn(6, 1, 2)
    every = lstm(x, torch.ones(6, 3, dtype=torch.bool))
    (g_every,) = torch.autograd.grad(every.square().sum(), x)
    masked = lstm(torch.cat([x, junk], dim=1), torch.tensor([[True] * 3 + [False]] * 6))
    (g_masked,) = torch.autograd.grad(masked.square().sum(), x)
    torch.testing.assert_close(every, masked)
    torch.testing.assert_close(g_every, g_masked)


@pytest.fixture(scope="module", params=ARCHS)
def exported(request, tmp_path_factory):
    arch = request.param
    actor = make_actor(arch, seed=3)
    tmp = tmp_path_factory.mktemp(arch)
    ckpt = save_checkpoint(
        tmp / "ckpt.pt",
        actor=actor.state_dict(),
        actor_config=actor.config.to_dict(),
        train_config={"n_robots": 6, "targets": "calibrated"},
        pads=PADS,
    )
    result = export_checkpoint(ckpt, tmp / "model.onnx", manifest=tmp / "manifest.yaml", name=arch)
    return actor, result


def test_export_writes_three_files_stamped_with_the_arch(exported):
    actor, result = exported
    paths = part_paths(result.path)
    assert all(p.is_file() for p in paths.values())
    assert result.metadata["arch"] == actor.config.arch and result.metadata["comm_part"] == "encoder"
    assert result.manifest_entry["arch"] == actor.config.arch
    model = CommModel(result.path)
    assert model.rounds == 2 and model.pads == PADS and is_comm_model(result.path)
    assert not is_comm_model(paths["round"])
    from onboard.model import ModelError, PolicyModel

    with pytest.raises(ModelError, match="policy contract"):  # the robots' agent has no message channel
        PolicyModel(result.path)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_onnx_runner_matches_the_torch_actor_on_vecenv_states(exported, seed):
    actor, result = exported
    view = VIEWS[actor.config.arch]
    model = CommModel(result.path)
    rows_env = VecEnv(4, 6, 2, 2, target_speed=0.4, seed=seed, comm_view=view)
    plain_env = VecEnv(4, 6, 2, 2, target_speed=0.4, seed=seed)
    rows, obs = rows_env.reset(), plain_env.reset()
    rng = np.random.default_rng(seed)
    for _ in range(3):
        want = logits_of(actor, rows).numpy()
        got = model.team_logits(model.observe(obs, plain_env.world))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)
        assert np.abs(want).max() > 0.1  # the comparison is not of near-zero numbers
        act = rng.integers(0, spec.N_ACTIONS, (4, 6))
        rows, obs = rows_env.step(act)[0], plain_env.step(act)[0]
    # teams larger than the training pads (S = N - 1 neighbour slots in the runner)
    state = random_team_state(3, {"robots": 8, "targets": 3, "obstacles": 4}, seed=seed)
    for g, w in zip(runner_team_outputs(model, state), torch_team_outputs(actor, state), strict=True):
        np.testing.assert_allclose(g, w, rtol=0, atol=1e-4)


def test_a_round_reads_nothing_of_its_masked_sender_slots(exported):
    """The exported round, and the torch round it is made from, give the same next state whatever masked
    sender slots hold (NaN here); a slot that is not masked does change it."""
    actor, result = exported
    model = CommModel(result.path)
    g = torch.Generator().manual_seed(4)
    m, s, h = 3, 4, actor.config.hidden
    hidden, ego = torch.randn(m, h, generator=g), torch.randn(m, spec.EGO_DIM, generator=g)
    n_hidden, n_ego = torch.randn(m, s, h, generator=g), torch.randn(m, s, spec.EGO_DIM, generator=g)
    mask = torch.tensor([[1, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0]], dtype=torch.float32)
    junk = mask.unsqueeze(-1) > 0.5
    nan_hidden = torch.where(junk, n_hidden, torch.full_like(n_hidden, float("nan")))
    nan_ego = torch.where(junk, n_ego, torch.full_like(n_ego, float("nan")))
    with torch.no_grad():
        want = actor.round_update(hidden, ego, n_hidden, n_ego, mask)
        torch.testing.assert_close(actor.round_update(hidden, ego, nan_hidden, nan_ego, mask), want)
        opened = mask.clone()
        opened[1, 1] = 1.0
        assert not torch.allclose(actor.round_update(hidden, ego, n_hidden, n_ego, opened)[1], want[1])
    got = model.round_update(*(x.numpy() for x in (hidden, ego, nan_hidden, nan_ego, mask)))
    np.testing.assert_allclose(got, want.numpy(), rtol=0, atol=1e-5)


def test_meca_eval_runs_an_exported_comm_model(exported):
    from sim.evaluate import evaluate, make_policy, model_preset_warning

    actor, result = exported
    policy, reset = make_policy(str(result.path), 6, 2)
    env = VecEnv(2, 6, 2, 2, seed=5, comm_view=VIEWS[actor.config.arch])
    plain = VecEnv(2, 6, 2, 2, seed=5)
    rows, obs = env.reset(), plain.reset()
    np.testing.assert_array_equal(policy(obs, plain.world), logits_of(actor, rows).numpy().argmax(-1))
    assert reset is None
    assert model_preset_warning(str(result.path), "calibrated") is None
    assert "trained on targets" in model_preset_warning(str(result.path), "mpe-f5")
    out = evaluate(str(result.path), 6, 2, 2, 0.0, episodes=2, seeds=1)
    assert out.episodes == 2 and 0.0 <= out.success_rate <= 1.0


def test_a_changed_round_file_is_refused(exported, tmp_path):
    import shutil

    from onboard.model import ModelError

    _, result = exported
    for path in part_paths(result.path).values():
        shutil.copy(path, tmp_path / path.name)
    round_file = part_paths(tmp_path / result.path.name)["round"]
    round_file.write_bytes(round_file.read_bytes() + b"\0")
    with pytest.raises(ModelError, match="sha256"):
        CommModel(tmp_path / result.path.name)


@pytest.mark.parametrize("arch", ARCHS)
def test_a_tiny_mappo_run_with_dagger_and_ppo(arch, tmp_path):
    from training.mappo import Trainer, trainer_from_checkpoint

    cfg = TrainConfig(
        arch=arch,
        n_robots=3,
        n_targets=1,
        n_obstacles=1,
        teams=("N3K1L1", "N4K1L2") if arch == "commd" else (),
        hidden=16,
        n_envs=4,
        n_steps=4,
        epochs=1,
        minibatches=2,
        torch_threads=1,
        eval_episodes=2,
        checkpoint_every_s=1e9,
        dagger=DaggerConfig(steps_per_iter=3, minibatch=32, epochs=1),
        stages=(StageConfig(target_speed=0.4, dagger_iters=1, updates=2, critic_warmup=0),),
    )
    tr = Trainer(cfg, tmp_path)
    assert isinstance(tr.actor, CommActor) and tr.opt_move is None
    before = {k: v.clone() for k, v in tr.actor.state_dict().items()}
    tr.run(max_updates=2)  # one DAgger iteration (greedy evaluation after it), one PPO update
    assert tr.state.global_update == 2
    assert any(not torch.equal(before[k], v) for k, v in tr.actor.state_dict().items())
    members = tr.pads[0] + 1
    assert tr.env_obs["ego"].shape == (4, 3, members, 4)
    if cfg.teams:
        assert [t.obs["ego"].shape[1:] for t in tr.teams] == [(3, members, 4), (4, members, 4)]
    resumed = trainer_from_checkpoint(tmp_path / "checkpoint.pt", tmp_path / "resumed")
    assert resumed.env.comm_view == VIEWS[arch]
    resumed.run(max_updates=1)
    assert resumed.state.global_update == 3


@pytest.mark.parametrize("arch", ARCHS)
def test_encoding_each_distinct_member_once_changes_no_output_or_gradient(arch):
    """Team rows repeat every member's observation; the actor encodes each once. Logits and gradients of a
    batch of whole teams, rows shuffled, equal those of encoding every row, and fewer rows reach the encoder."""
    env = VecEnv(4, 6, 2, 2, seed=3, comm_view=VIEWS[arch])
    obs = env.reset()
    for _ in range(3):
        obs, _, _, _ = env.step(np.random.default_rng(0).integers(0, spec.N_ACTIONS, (4, 6)))
    perm = torch.randperm(24, generator=torch.Generator().manual_seed(0))
    flat = {k: torch.from_numpy(v.reshape(24, *v.shape[2:]))[perm] for k, v in obs.items()}
    results = []
    for dedupe in (True, False):
        actor = make_actor(arch).train()
        actor.dedupe_members = dedupe
        encoded: list[int] = []
        hook = actor.f_ego.register_forward_hook(lambda m, i, o, seen=encoded: seen.append(i[0].shape[0]))
        logits = actor(flat)
        hook.remove()
        (logits * torch.linspace(-1, 1, logits.numel()).reshape(logits.shape)).sum().backward()
        grads = [p.grad.clone() for p in actor.parameters()]
        results.append((logits.detach(), grads, encoded[0]))
    (l1, g1, n1), (l0, g0, n0) = results
    torch.testing.assert_close(l1, l0, rtol=1e-5, atol=1e-6)
    for a, b in zip(g1, g0, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)  # float sums in another order
    assert n0 == 24 * 6  # every member of every row
    assert n1 <= 4 * 6 + 1  # each robot of each episode once (plus one all-zero padded member, if any)


@pytest.mark.parametrize("arch", ARCHS)
def test_a_member_that_differs_below_the_hash_is_a_group_of_its_own_and_the_rest_stay_shared(arch):
    """Two member observations that differ only by a velocity of 1e-34 hash alike (the float64 sum rounds it
    away); the near-twin is encoded apart, the batch's other members still once each, and the logits are
    those of encoding every row."""
    env = VecEnv(4, 6, 2, 2, seed=3, comm_view=VIEWS[arch])
    obs = env.reset()
    for _ in range(3):
        obs, _, _, _ = env.step(np.random.default_rng(0).integers(0, spec.N_ACTIONS, (4, 6)))
    flat = {k: torch.from_numpy(v.reshape(24, *v.shape[2:]).copy()) for k, v in obs.items()}
    ego = flat["ego"]
    copies = (ego == ego[5, 2]).all(-1)  # every row's copy of row 5's member 2 (its ego is unique to it)
    assert copies.sum() > 1
    ego[..., 2][copies] = 0.0  # the member stands still in x ...
    ego[5, 2, 2] = 1e-34  # ... but in row 5 moves by 1e-34 m/s, below what the hash can see
    results = []
    for dedupe in (True, False):
        actor = make_actor(arch)
        actor.dedupe_members = dedupe
        encoded: list[int] = []
        hook = actor.f_ego.register_forward_hook(lambda m, i, o, seen=encoded: seen.append(i[0].shape[0]))
        with torch.no_grad():
            results.append((actor(flat), encoded[0]))
        hook.remove()
    (l1, n1), (l0, n0) = results
    torch.testing.assert_close(l1, l0, rtol=1e-5, atol=1e-6)
    assert n0 == 24 * 6
    assert n1 <= 4 * 6 + 2  # the batch's members once each, the near-twin once more (and a padded member)
    m = flat["ego"].shape[0] * flat["ego"].shape[1]
    parts = tuple(flat[k].reshape(m, -1) for k in ("ego", "targets", "targets_mask", "obstacles", "obstacles_mask"))
    first, inverse = make_actor(arch)._distinct_members(parts)
    key = torch.cat(parts, dim=-1)
    assert torch.equal(key[first][inverse], key)  # every row is exactly its group's first


@pytest.mark.parametrize("arch", ARCHS)
def test_padding_is_cut_without_changing_an_output_or_gradient(arch):
    """N6K2L2 rows padded to the curriculum's largest team (ten members, three target and six obstacle
    slots): the actor drops the unused member columns and slots, with the logits and gradients of the
    padded computation, and its LSTMs run over the slots in use only."""
    env = VecEnv(4, 6, 2, 2, seed=5, pads=(9, 3, 6), comm_view=VIEWS[arch])
    obs = env.reset()
    for _ in range(3):
        obs, _, _, _ = env.step(np.random.default_rng(1).integers(0, spec.N_ACTIONS, (4, 6)))
    flat = {k: torch.from_numpy(v.reshape(24, *v.shape[2:])) for k, v in obs.items()}
    assert flat["ego"].shape[1] == 10 and flat["obstacles"].shape[2] == 6
    s1, s0 = _same_outputs_cut_and_padded(arch, flat)
    s1, s0 = s1[0], s0[0]
    assert s0 == 6 and s1 <= 2  # the obstacle LSTM's steps: every slot, then the two obstacles' slots


@pytest.mark.parametrize("arch", ARCHS)
def test_a_batch_of_several_team_sizes_runs_each_cut_to_its_own_padding(arch):
    """A DAgger-like minibatch: rows of N6K2L2, N8K2L4 and N10K2L3 episodes, padded alike and shuffled. The
    actor runs one batch per padding, each cut to its own, with the logits and gradients of the padded
    computation in the batch's row order."""
    pads = (9, 3, 6)
    rows = {k: [] for k in spec.OBS_KEYS}
    for seed, (n, k, lo) in enumerate(((6, 2, 2), (8, 2, 4), (10, 2, 3))):
        env = VecEnv(2, n, k, lo, seed=seed, pads=pads, comm_view=VIEWS[arch])
        obs = env.reset()
        for _ in range(2):
            obs, _, _, _ = env.step(np.random.default_rng(seed).integers(0, spec.N_ACTIONS, (2, n)))
        for key, v in obs.items():
            rows[key].append(torch.from_numpy(v.reshape(2 * n, *v.shape[2:])))
    perm = torch.randperm(48, generator=torch.Generator().manual_seed(2))
    flat = {k: torch.cat(v)[perm] for k, v in rows.items()}
    s1, s0 = _same_outputs_cut_and_padded(arch, flat)
    assert s0 == [6]
    assert len(s1) >= 2 and min(s1) <= 2 and max(s1) <= 4  # one LSTM run per padding, none over six slots


def _same_outputs_cut_and_padded(arch: str, flat: dict) -> tuple[list[int], list[int]]:
    """Logits and gradients of the actor with its savings (`dedupe_members`) equal those without; returns the
    obstacle LSTM's step counts of its runs, with and without."""
    results = []
    for dedupe in (True, False):
        actor = make_actor(arch).train()
        actor.dedupe_members = dedupe
        steps: list[int] = []
        hook = actor.lstm_o.lstm.register_forward_hook(lambda m, i, o, seen=steps: seen.append(i[0].shape[1]))
        logits = actor(flat)
        hook.remove()
        (logits * torch.linspace(-1, 1, logits.numel()).reshape(logits.shape)).sum().backward()
        results.append((logits.detach(), [p.grad.clone() for p in actor.parameters()], steps))
    (l1, g1, s1), (l0, g0, s0) = results
    torch.testing.assert_close(l1, l0, rtol=1e-5, atol=1e-6)
    for a, b in zip(g1, g0, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)  # float sums in another order
    return s1, s0
