"""Bad input becomes a Python exception with a clear message, never a Rust panic."""

import pytest

import marvin


def test_unknown_keyword(dataset):
    with pytest.raises(TypeError, match="unknown argument.*agnets"):
        marvin.env(dataset=dataset, agnets=2)
    with pytest.raises(TypeError, match="unknown argument"):
        marvin.VecEnv(2, dataset=dataset, sed=1)


def test_folder_that_is_not_a_dataset(tmp_path):
    with pytest.raises(marvin.MarvinError, match=str(tmp_path.name)):
        marvin.env(dataset=tmp_path)
    with pytest.raises(marvin.MarvinError):
        marvin.env(dataset=tmp_path / "missing")


def test_bad_settings(dataset):
    with pytest.raises(marvin.MarvinError, match="bucket"):
        marvin.env(dataset=dataset, max_size=7)
    with pytest.raises(marvin.MarvinError, match="agents"):
        marvin.env(dataset=dataset, agents=1000)
    with pytest.raises(marvin.MarvinError):
        marvin.env(dataset=dataset, passes="uniform:zero")
    with pytest.raises(marvin.MarvinError):
        marvin.env(dataset=dataset, traffic="sumo-ish")
    with pytest.raises(marvin.MarvinError, match="out of range"):
        marvin.env(dataset=dataset, episode=10_000)


def test_action_outside_the_mask(dataset):
    env = marvin.env(dataset=dataset)
    n = env.n
    with pytest.raises(marvin.InvalidActionError, match="outside"):
        env.step(n + 5)
    with pytest.raises(marvin.InvalidActionError, match="outside"):
        env.step(-1)
    with pytest.raises(marvin.InvalidActionError, match="retire"):
        env.step(n)  # paper: retiring is masked while much remains
    with pytest.raises(marvin.InvalidActionError, match="integer"):
        env.step("north")
    obs = env.observe(env.agent_selection)
    mapped = [v for v in range(n) if obs["action_mask"][v] == 0]
    if mapped:
        with pytest.raises(marvin.InvalidActionError, match="already mapped"):
            env.step(mapped[0])
    # The episode is unharmed by the refused actions.
    env.step(int(obs["action_mask"][:n].argmax()))


def test_stepping_a_finished_env(dataset):
    env = marvin.parallel_env(dataset=dataset)
    obs, _ = env.reset()
    greedy = marvin.policy("greedy")
    while env.agents:
        obs, *_ = env.step({a: greedy.act(obs[a]) for a in env.deciding()})
    with pytest.raises(marvin.EpisodeFinishedError):
        env.step({})
    with pytest.raises(marvin.EpisodeFinishedError):
        env.episode.step(0, 0)


def test_policies(dataset):
    with pytest.raises(marvin.MarvinError, match="unknown method"):
        marvin.policy("gredy")
    with pytest.raises(marvin.MarvinError, match="weights"):
        marvin.policy("marvin")
    with pytest.raises(TypeError):
        marvin.policy("greedy").act({"features": None})
    env = marvin.env(dataset=dataset)
    obs = env.observe(env.agent_selection)
    p = marvin.policy("greedy")
    env.step(p.act(obs))
    with pytest.raises(marvin.InvalidActionError, match="stale"):
        p.act(obs)
