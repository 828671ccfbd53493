"""Cell mechanisms: typed synapse options, initial gates at their fixed points for the given
parameters, the one Hill function."""

import pytest
import torch

from ngvu_torch.cell import endfoot, smc_ec
from ngvu_torch.cell.synapse import (SCHEMA, SUBMODELS, NoiseForm, ReleaseLaw, Synapse, SynapseOptions,
                                     options_for)
from ngvu_torch.errors import ConfigError
from ngvu_torch.integrate import gates
from ngvu_torch.params import load_params

GATES = ("m", "h", "n", "mc")


def _gate_drift(syn, y, p):
    """``{row: (a, b x)}`` of every bouton gate at t = 0."""
    a, b = syn.drift(torch.tensor(0.0, dtype=torch.float64), y, p)
    rows = [f"{tr}_{g}" for tr in ("glu", "gaba") for g in GATES]
    return {r: (a[SCHEMA.idx[r]], b[SCHEMA.idx[r]] * y[SCHEMA.idx[r]]) for r in rows}


@pytest.mark.parametrize("overrides", [{"neuron.v_half": -30.0}, {"neuron.v_half": -50.0, "neuron.k_ca": 5.0}])
def test_gates_start_at_their_fixed_point_for_the_given_parameters(overrides):
    ps = load_params(SUBMODELS, "paper", overrides)
    syn = Synapse(ps, options_for("paper"))
    y = syn.init_state(1)
    default = Synapse(load_params(SUBMODELS, "paper"), options_for("paper")).init_state(1)
    assert float(y[SCHEMA.idx["glu_mc"]]) > 2.0 * float(default[SCHEMA.idx["glu_mc"]])  # the gate moved
    for row, (a, bx) in _gate_drift(syn, y, syn.param_table(1)).items():
        assert float(a) > 0.0
        assert abs(float(a - bx)) <= 1e-14 * float(a), row  # zero drift to round-off


def test_per_column_neuron_values_give_per_column_fixed_points():
    ps = load_params(SUBMODELS, "paper")
    syn = Synapse(ps, options_for("paper"))
    cols = {"neuron.v_half": torch.tensor([-17.0, -30.0, -45.0], dtype=torch.float64)}
    y = syn.init_state(3, per_batch=cols)
    mc = y[SCHEMA.idx["glu_mc"]]
    assert bool((mc[1:] > mc[:-1]).all())
    for row, (a, bx) in _gate_drift(syn, y, syn.param_table(3, cols)).items():
        assert bool(((a - bx).abs() <= 1e-14 * a).all()), row
    assert torch.equal(y[:, 0], syn.init_state(1)[:, 0])  # the default column as without per_batch


def test_authors_initial_state_is_theirs():
    ps = load_params(SUBMODELS, "seed", {"neuron.v_half": -30.0})
    y = Synapse(ps, options_for("seed")).init_state(1)[:, 0]
    s = dict(zip(SCHEMA.names, y.tolist()))
    assert (s["glu_v"], s["glu_m"], s["glu_h"], s["glu_n"], s["glu_mc"]) == (-59.94, 0.1, 0.6, 0.3, 0.0)
    assert (s["glu_t_since"], s["gaba_t_since"], s["glu_cleft"]) == (-1000.0, 0.0, 1e-3)


def test_options_are_enums_with_the_stored_strings():
    o = options_for("seed")
    assert o.release_law is ReleaseLaw.AUTHORS_STEP and o.authors_code and not options_for("paper").authors_code
    assert (o.release_law, o.bouton_ip3_drive, o.noise_form, o.postsynaptic) == (
        "seed_step", "cleft", "seed", "seed_coded")  # the values written into output configs
    assert SynapseOptions(noise_form="seed").noise_form is NoiseForm.AUTHORS_ABS
    assert (options_for("paper", release_law="seed_step", stepping="fixed")
            == SynapseOptions(release_law=ReleaseLaw.AUTHORS_STEP))


@pytest.mark.parametrize("changes, expected", [
    ({"release_law": "sedd"}, ["release_law", "'sedd'", "rate, seed_step"]),
    ({"bouton_ip3_drive": "astro"}, ["bouton_ip3_drive", "'astro'", "extrasynaptic, cleft"]),
    ({"noise_form": None}, ["noise_form", "None", "sum, seed"]),
    ({"postsynaptic": "receptors"}, ["postsynaptic", "'receptors'", "receptor, seed_coded"]),
    ({"noise": 1}, ["noise", "1", "True, False"]),
    ({"events": "no"}, ["events", "'no'", "True, False"]),
    ({"default_dt_ms": 0.0}, ["default_dt_ms", "0.0", "> 0"]),
    ({"default_dt_ms": "0.01"}, ["default_dt_ms", "'0.01'", "> 0"]),
    ({"noize": False}, ["unknown synapse option", "'noize'", "release_law, bouton_ip3_drive, noise_form, "
                        "postsynaptic, noise, events, default_dt_ms"]),
])
def test_unknown_option_values_and_names_are_config_errors(changes, expected):
    with pytest.raises(ConfigError) as err:
        options_for("paper", **changes)
    for text in expected:
        assert text in str(err.value)


def test_one_hill_function():
    """The vascular mechanisms use the shared Hill curve: for x >= 0 bitwise the x^n/(x^n + k^n) they had."""
    assert smc_ec.hill is gates.hill and endfoot.hill is gates.hill
    x = torch.tensor([0.0, 0.3, 2.0, 17.0], dtype=torch.float64)
    assert torch.equal(gates.hill(x, 0.7, 2.5), x**2.5 / (x**2.5 + 0.7**2.5))
    assert torch.equal(gates.hill(x, 0.7, 2, 3.0), 3.0 * x**2 / (x**2 + 0.7**2))
    assert torch.equal(gates.hill(-x, 0.7, 2), torch.zeros_like(x))  # negative x counts as 0
