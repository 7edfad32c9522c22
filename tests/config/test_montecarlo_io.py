"""The [montecarlo] table: a good table parses into the distributions it names; every
bad entry is a ConfigError naming the file, line, variable and key."""

import math
import pathlib

import pytest

import kitejax as kj
from kitejax.config._montecarlo import load_montecarlo

ROOT = pathlib.Path(__file__).resolve().parents[2]
MC_FILE = ROOT / "data" / "systems" / "canopy_payload_mc.toml"
PLANAR = ROOT / "data" / "systems" / "planar_1964.toml"

TRUNC = 'distribution = "truncated-normal"'
GOOD = f"""[montecarlo]
system = "{PLANAR}"
samples = 12
seed = 3
chunk_size = 4
tau1 = 0
correlations = [["C_T", "dCN_dalpha", -0.3]]

[montecarlo.variables]
"C_T" = {{ distribution = "normal", mean = 1.08, sigma = 0.05 }}
"dCN_dalpha" = {{ {TRUNC}, mean = -0.7, sigma = 0.1, high = -0.4 }}
"m_L" = {{ distribution = "log-normal", median = 93.2, sigma_log = 0.02 }}
"release.alpha_deg" = {{ distribution = "uniform", low = 0.0, high = 20.0 }}
"""


def _write(tmp_path, text):
    p = tmp_path / "mc.toml"
    p.write_text(text)
    return p


def test_bundled_file_parses():
    cfg = load_montecarlo(MC_FILE)
    names = [v.name for v in cfg.variables]
    assert "C_T[const]" in names and "release.theta_deg" in names
    assert cfg.correlations == {("C_T[const]", "C_N[a1]"): 0.5}
    assert cfg.samples == 1000 and cfg.seed == 1
    assert isinstance(cfg.case.system, kj.CanopyPayload)
    # The system file's own loader skips the table.
    assert isinstance(kj.load_system(MC_FILE), kj.CanopyPayload)


def test_separate_file_planar(tmp_path):
    cfg = load_montecarlo(_write(tmp_path, GOOD.replace("tau1 = 0\n", "t1 = 12.5\n")))
    d = {v.name: v.distribution for v in cfg.variables}
    assert d["C_T"] == kj.Normal(1.08, 0.05)
    assert d["dCN_dalpha"] == kj.TruncatedNormal(-0.7, 0.1, -math.inf, -0.4)
    assert d["m_L"] == kj.LogNormal(93.2, 0.02)
    assert d["release.alpha_deg"] == kj.Uniform(0.0, 20.0)
    assert cfg.case.t1 == 12.5 and cfg.chunk_size == 4
    assert cfg.case.y0.shape == (4,)


@pytest.mark.parametrize(
    "old,new,match",
    [
        (
            '"normal", mean = 1.08',
            '"gauss", mean = 1.08',
            r"mc.toml:9 key 'montecarlo.variables.C_T'.*'distribution'.*must be one of",
        ),
        (
            "sigma = 0.05",
            "sigma = -0.05",
            r"mc.toml:9 .*variable 'C_T': sigma must be > 0, got -0.05",
        ),
        ('"m_L" =', '"m_LL" =', r"mc.toml:11 .*unknown variable 'm_LL'"),
        ('"release.alpha_deg"', '"release.alt"', r"unknown variable 'release.alt'"),
        ("-0.3]]", "-1.3]]", r"mc.toml:6 .*must be in \[-1, 1\], got -1.3"),
        ('"dCN_dalpha", -0.3', '"C_X", -0.3', r"names 'C_X', which is not a variable"),
        ("high = -0.4", "hi = -0.4", r"variable 'dCN_dalpha'.*unknown key 'hi'"),
        ("high = -0.4", "sigmax = 1", r"unknown key 'sigmax'"),
        ("low = 0.0, high = 20.0", "low = 20.0, high = 0.0", r"needs low < high"),
        ("samples = 12", "samples = 0", r"mc.toml:3 key 'montecarlo.samples'.*>= 1"),
        ("seed = 3", "sed = 3", r"unknown key 'sed'"),
        (
            f'system = "{PLANAR}"',
            'system = "nowhere.toml"',
            r"system file 'nowhere.toml'",
        ),
        ('"m_L" = {', '"m_L" = 3 #', r"variable 'm_L' must be an inline table"),
    ],
)
def test_bad_tables(tmp_path, old, new, match):
    text = GOOD.replace("tau1 = 0\n", "")
    assert old in text
    with pytest.raises(kj.ConfigError, match=match):
        load_montecarlo(_write(tmp_path, text.replace(old, new)))


def test_truncated_needs_a_bound_and_table_present(tmp_path):
    text = GOOD.replace("tau1 = 0\n", "").replace(", high = -0.4", "")
    with pytest.raises(kj.ConfigError, match="truncated-normal needs low and/or high"):
        load_montecarlo(_write(tmp_path, text))
    with pytest.raises(kj.ConfigError, match=r"no \[montecarlo\] table"):
        load_montecarlo(PLANAR)
