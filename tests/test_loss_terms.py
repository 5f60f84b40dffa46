"""The AVRIL-type losses' public per-transition terms (``AVRILLoss.terms``, inherited by
``DROIDLoss``): ``forward`` is their reduction over the batch, whichever way the networks are
evaluated (heads called at the actions the terms read, or any module at every action), and they
are the tests' oracle's terms (tests/avril_reference.py)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from avril_reference import opaque_networks, reference_terms
from droid_rl.methods import METHODS, build_loss
from droid_rl.objectives import AVRILLoss

B, OBS, N_ACT, FEAT, N_DEMO = 6, 4, 5, 3, 3


def batch(features: bool) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    done = (torch.arange(B) % 2 == 1).unsqueeze(-1)
    data = {"observation": torch.randn(B, OBS, generator=g),
            "action": torch.randint(0, N_ACT, (B,), generator=g),
            "demonstrator": torch.arange(B) % N_DEMO,
            ("next", "observation"): torch.randn(B, OBS, generator=g),
            ("next", "action"): torch.randint(0, N_ACT, (B,), generator=g),
            ("next", "terminated"): done, ("next", "done"): done}
    if features:
        data["action_features"] = torch.randn(B, N_ACT, FEAT, generator=g)
        data[("next", "action_features")] = torch.randn(B, N_ACT, FEAT, generator=g)
    return TensorDict(data, batch_size=[B])


# "generic": the AVRIL-type presets' networks behind modules that take no action= (the loss runs
# them at every action); the anchors (BC, IQ-Learn) read every action of their network anyway
CASES = [(m, n) for m in sorted(METHODS)
         for n in (("heads", "generic") if METHODS[m].objective == "avril" else ("heads",))]


@pytest.mark.parametrize("features", [True, False])
@pytest.mark.parametrize(("method", "networks"), CASES)
def test_forward_is_the_terms_reduced_over_the_batch(method, networks, features):
    torch.manual_seed(0)
    kw = {"feature_dim": FEAT} if features else {}
    loss = build_loss(method, n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=N_ACT, hidden=(8,),
                      **kw)
    if networks == "generic":
        opaque_networks(loss)
    data = batch(features)
    out, terms = loss(data.clone()), loss.terms(data.clone())
    assert terms.batch_size == torch.Size([B])
    assert set(terms.keys()) == set(out.keys())
    assert [k for k in terms.keys() if k.startswith("loss_")] == loss.out_keys
    assert loss.reduction == "mean"
    for key in terms.keys():  # the losses and the diagnostics alike: means over the batch
        assert terms[key].shape == (B,), key
        torch.testing.assert_close(terms[key].mean(), out[key], rtol=0, atol=0, msg=key)
    params = list(loss.parameters())
    got = torch.autograd.grad(sum(terms[k].mean() for k in loss.out_keys), params,
                              allow_unused=True)
    want = torch.autograd.grad(sum(out[k] for k in loss.out_keys), params, allow_unused=True)
    for a, b in zip(got, want):
        assert (a is None) == (b is None) and (a is None or torch.equal(a, b))
    # the terms are per transition: the first term (the policy NLL; IQ-Learn's -r) is each
    # transition's own
    first = loss.out_keys[0]
    assert not torch.equal(terms[first], terms[first].mean().expand(B))
    if isinstance(loss, AVRILLoss):  # ... and the oracle's, transition by transition
        oracle = reference_terms(loss, data.clone())
        assert set(oracle.keys()) == set(terms.keys())
        for key in terms.keys():
            torch.testing.assert_close(terms[key], oracle[key], rtol=1e-5, atol=1e-6, msg=key)


def test_a_summed_loss_is_the_terms_summed():
    torch.manual_seed(0)
    base = build_loss("droid", n_demonstrators=N_DEMO, obs_dim=OBS, n_actions=N_ACT, hidden=(8,))
    loss = type(base)(base.reward_network, base.value_network, enhancement_2=True, reduction="sum")
    data = batch(False)
    out, terms = loss(data.clone()), loss.terms(data.clone())
    for key in loss.out_keys:
        torch.testing.assert_close(terms[key].sum(), out[key], rtol=0, atol=0, msg=key)
    torch.testing.assert_close(terms["td_mean"].mean(), out["td_mean"], rtol=0, atol=0)
