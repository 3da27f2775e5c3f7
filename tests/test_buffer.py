import numpy as np
import pytest
import torch

from dsac.buffer import ReplayBuffer


def filled(capacity=5, n=3, seed=0, **kwargs):
    buf = ReplayBuffer(capacity, (2,), n_actions=3, seed=seed, **kwargs)
    for i in range(n):
        buf.add([i, -i], i % 3, float(i), [i + 1, -i - 1], terminated=(i % 2 == 1))
    return buf


def test_add_and_sample_types_and_shapes():
    buf = filled(n=4)
    assert len(buf) == 4
    batch = buf.sample(4)
    assert batch.obs.shape == (4, 2) and batch.obs.dtype == torch.float32
    assert batch.actions.shape == (4,) and batch.actions.dtype == torch.int64
    assert batch.rewards.shape == (4,) and batch.terminated.shape == (4,)
    # each sampled transition is a stored one: next_obs = obs + (1, -1), reward = obs[0]
    assert torch.equal(batch.next_obs, batch.obs + torch.tensor([1.0, -1.0]))
    assert torch.equal(batch.rewards, batch.obs[:, 0])
    assert torch.equal(batch.terminated, (batch.obs[:, 0] % 2 == 1).float())


def test_wrap_around_overwrites_oldest():
    buf = filled(capacity=3, n=5)
    assert len(buf) == 3 and buf.pos == 2
    assert sorted(buf.obs[:, 0].tolist()) == [2.0, 3.0, 4.0]  # 0 and 1 overwritten
    assert buf.obs[0, 0] == 3.0 and buf.obs[1, 0] == 4.0 and buf.obs[2, 0] == 2.0
    assert buf.add([5.0, 0.0], 0, 0.0, [5.0, 0.0], False) == 2  # add returns the slot it wrote
    assert buf.obs[2, 0] == 5.0 and buf.add([6.0, 0.0], 0, 0.0, [6.0, 0.0], False) == 0


def test_terminated_not_truncated_is_stored():
    buf = ReplayBuffer(4, (1,), n_actions=2)
    final_obs = np.array([7.0])  # true final observation of a time-limit truncation
    buf.add([6.0], 0, 1.0, final_obs, terminated=False)  # truncated: must still bootstrap
    buf.add([1.0], 1, 1.0, [2.0], terminated=True)
    assert buf.terminated[0] == 0.0 and buf.terminated[1] == 1.0
    assert buf.next_obs[0, 0] == 7.0


def test_box_actions():
    buf = ReplayBuffer(4, (3,), action_shape=(2,))
    buf.add(np.zeros(3), [0.5, -0.25], 0.0, np.ones(3), False)
    batch = buf.sample(1)
    assert batch.actions.dtype == torch.float32 and batch.actions.tolist() == [[0.5, -0.25]]
    with pytest.raises(ValueError, match="action shape"):
        buf.add(np.zeros(3), [0.5], 0.0, np.ones(3), False)


def test_state_round_trip_gives_identical_next_sample(tmp_path):
    buf = filled(capacity=6, n=9, seed=3)
    buf.sample(4)  # advance the generator
    state = buf.state_dict()
    torch.save(state, tmp_path / "buffer.pt")
    state = torch.load(tmp_path / "buffer.pt", weights_only=True)
    other = ReplayBuffer(6, (2,), n_actions=3, seed=99)
    other.load_state_dict(state)
    assert (len(other), other.pos) == (len(buf), buf.pos)
    for a, b in zip(buf.sample(5), other.sample(5), strict=True):
        assert torch.equal(a, b)
    # writes continue at the same position
    buf.add([9, 9], 0, 0.0, [9, 9], False)
    other.add([9, 9], 0, 0.0, [9, 9], False)
    assert np.array_equal(buf.obs, other.obs)


def test_load_rejects_other_capacity():
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(7, (2,), n_actions=3).load_state_dict(filled(capacity=6).state_dict())


def test_seeding():
    a, b, c = (filled(capacity=10, n=8, seed=s) for s in (1, 1, 2))
    assert torch.equal(a.sample(8).obs, b.sample(8).obs)
    assert not torch.equal(filled(capacity=10, n=8, seed=1).sample(8).obs, c.sample(8).obs)


@pytest.mark.parametrize(
    "obs,reward,next_obs,field",
    [([np.nan, 0], 0.0, [0, 0], "obs"), ([0, 0], np.inf, [0, 0], "reward"),
     ([0, 0], 0.0, [0, -np.inf], "next_obs")],
)
def test_rejects_non_finite(obs, reward, next_obs, field):
    buf = ReplayBuffer(3, (2,), n_actions=2)
    with pytest.raises(ValueError, match=rf"non-finite.*{field}|{field}.*non-finite|non-finite {field}"):
        buf.add(obs, 0, reward, next_obs, False)
    assert len(buf) == 0


def test_bad_arguments():
    for capacity in (0, -1, 2.5):
        with pytest.raises(ValueError, match="capacity"):
            ReplayBuffer(capacity, (2,), n_actions=2)
    with pytest.raises(ValueError, match="exactly one"):
        ReplayBuffer(3, (2,))
    with pytest.raises(ValueError, match="exactly one"):
        ReplayBuffer(3, (2,), action_shape=(1,), n_actions=2)
    buf = filled(n=2)
    with pytest.raises(ValueError, match="batch_size 3 > 2"):
        buf.sample(3)
    with pytest.raises(ValueError, match="obs shape"):
        buf.add([0, 0, 0], 0, 0.0, [0, 0], False)
