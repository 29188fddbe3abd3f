"""Structure and spot checks of the thesis targets (runtime/studies/thesis_*.json).

Besides the schema, the checks recompute printed numbers from other printed numbers
(improvement rates, Ziegler-Nichols gains, the unobservability point, unit conversions),
which validates the reading of each table's columns.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
STUDIES = ROOT / "runtime" / "studies"
# Where the plain-text theses may be (docs/theses.md): $EOMC_THESES, docs/theses/, ../shared/seeds/.
THESIS_DIRS = [Path(d) for d in [os.environ.get("EOMC_THESES")] if d] + [ROOT / "docs" / "theses",
                                                                         ROOT.parent / "shared" / "seeds"]
FILES = {"leonard": "leonard/thesis.json", "homer": "homer/thesis.json"}
KINDS = {"table", "text", "figure", "parameter", "datasheet"}
RELATIONS = {"=", "~", "<", "<=", ">", ">="}
ID_RE = re.compile(r"^[A-Za-z0-9_]+(\.[A-Za-z0-9_]+)+$")
LINE_RE = re.compile(r"\blines? (\d+)(?:-(\d+))? of the seed\b")


def load(name: str) -> dict:
    with (STUDIES / FILES[name]).open(encoding="utf-8") as fh:
        return json.load(fh)


@pytest.fixture(scope="module", params=sorted(FILES))
def doc(request: pytest.FixtureRequest) -> dict:
    return load(request.param)


@pytest.fixture(scope="module")
def leo() -> dict[str, float | None]:
    return {e["id"]: e["value"] for e in load("leonard")["entries"]}


@pytest.fixture(scope="module")
def hom() -> dict[str, float | None]:
    return {e["id"]: e["value"] for e in load("homer")["entries"]}


# --------------------------------------------------------------------------- structure
def test_structure(doc: dict) -> None:
    assert isinstance(doc["source"], str) and doc["source"].startswith("seeds/")
    entries = doc["entries"]
    assert len(entries) > 50
    ids = [e["id"] for e in entries]
    assert len(ids) == len(set(ids)), "duplicate ids"
    for e in entries:
        assert set(e) <= {"id", "value", "printed", "unit", "where", "text", "note", "kind", "relation",
                          "not_reproducible"}, e
        assert ID_RE.match(e["id"]), e["id"]
        v = e["value"]
        assert v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)
                             and math.isfinite(v)), e
        if v is None:
            assert e.get("note") and e.get("not_reproducible"), f"{e['id']}: a null value is not reproducible"
        assert isinstance(e.get("not_reproducible", "x"), str) and e.get("not_reproducible", "x").strip(), e["id"]
        assert isinstance(e["unit"], str) and e["unit"].strip(), e["id"]
        assert e["text"].strip() and LINE_RE.search(e["where"]), e["id"]
        assert e["kind"] in KINDS and e["relation"] in RELATIONS, e["id"]


def thesis_text(name: str) -> Path | None:
    """The plain-text thesis ``name`` from the first folder of THESIS_DIRS that has it."""
    return next((d / name for d in THESIS_DIRS if (d / name).is_file()), None)


def test_printed_text_is_in_the_raw_text(doc: dict) -> None:
    """The printed precision comes from the printed text: every value stated as '=' or '~'
    carries it, and it is a piece of the OCR snippet (digits, or the words of the statement)."""
    for e in doc["entries"]:
        if e["value"] is not None and e["relation"] in ("=", "~"):
            assert isinstance(e.get("printed"), str) and e["printed"].strip(), e["id"]
        if "printed" in e:
            assert e["printed"] in e["text"], e["id"]
            try:
                shown = float(e["printed"])
            except ValueError:
                continue
            # the printed number is the value, possibly in another unit: a nonzero ratio
            assert (shown == 0) == (e["value"] == 0), e["id"]


def test_text_is_raw_ocr_at_cited_line(doc: dict) -> None:
    name = Path(doc["source"].split(":")[0]).name
    seed = thesis_text(name)
    if seed is None:
        pytest.skip(f"thesis text {name} not found: put it in docs/theses/ or set EOMC_THESES to the "
                    f"folder holding it (docs/theses.md)")
    lines = seed.read_text(encoding="utf-8").split("\n")
    for e in doc["entries"]:
        m = LINE_RE.search(e["where"])
        lo = int(m.group(1))
        hi = int(m.group(2) or lo)
        assert e["text"] in "\n".join(lines[lo - 1:hi]), f"{e['id']}: text not at line {lo}"


def test_ahp_inputs_present() -> None:
    d = load("leonard")["ahp"]
    assert d["alternatives"] == ["car_like", "differential"]
    leaves = {"experience", "innovation", "rug_stab", "complexity", "bulk", "time", "money"}
    for alt in d["alternatives"]:
        assert set(d["ratings"][alt]) == leaves
        assert all(1 <= r <= 9 for r in d["ratings"][alt].values())
    assert d["synthesis"]["value"] in {"raw", "distributive", "ideal"}
    # the synthesis was chosen by fitting Table 2.1: it names the thesis numbers it fits
    ids = {e["id"] for e in load("leonard")["entries"]}
    for f in d["synthesis"]["fitted_to"]:
        assert f in ids or (f.endswith(".") and any(i.startswith(f) for i in ids)), f


# --------------------------------------------------------------------------- Leonard spot values
def test_leonard_spot_values(leo: dict) -> None:
    assert leo["singularity.L_S"] == 0.8297
    assert leo["ahp.differential"] == 0.676 and leo["ahp.car_like"] == 0.324
    assert leo["table4_1.no_encoders.x.min"] == 0.02
    assert leo["table4_1.encoders.phi.max"] == 0.0206
    assert leo["table4_2.ts0_2.x.max"] == 0.0822 and leo["table4_2.ts0_5.x.max"] == 0.4572
    assert leo["optimal_S.forward"] == 0.4
    assert leo["optimal_S.backward"] == pytest.approx(leo["table3_4.L"] / 3, abs=5e-5)   # 'in the back' (the back third)
    assert leo["lqr.Q1.x"] == 400 and leo["lqr.Q2.u_L"] == 0.0017


def test_unobservability_point_from_table3_4(leo: dict) -> None:
    # eq. 92: L_S = L_A - V/alpha = L_A - J_A / (m (L_A - L_B)), eqs. 9-10, 37.
    la, lb, length, w = (leo[f"table3_4.{k}"] for k in ("L_A", "L_B", "L", "W"))
    ja_over_m = (length**2 + w**2) / 12.0 + (la - lb) ** 2
    assert la - ja_over_m / (la - lb) == pytest.approx(leo["singularity.L_S"], abs=5e-5)
    assert leo["singularity.L_S_fig4_7"] == pytest.approx(leo["singularity.L_S"], abs=0.005)


def test_table2_4_matches_table3_4(leo: dict) -> None:
    assert leo["table2_4.width"] == pytest.approx(leo["table3_4.W"])
    assert leo["table2_4.length"] == pytest.approx(leo["table3_4.L"])
    assert leo["table2_4.drive_wheel_diameter"] / 2 == pytest.approx(leo["table3_4.R"])
    assert leo["table2_4.weight"] == pytest.approx(leo["table3_4.m"], rel=0.005)
    assert leo["datasheet.C40_400A.k_T"] == pytest.approx(leo["table3_4.k_T"], rel=0.005)
    assert leo["datasheet.C40_400A.R_a"] == leo["table3_4.R_a"]
    # Erratum L1: the printed k_E is the datasheet constant per rev/s.
    assert leo["datasheet.C40_400A.k_E"] * 2 * np.pi == pytest.approx(leo["table3_4.k_E"], rel=1e-3)


def test_speed_printed_in_m_per_s_is_not_the_mph_value(leo: dict) -> None:
    # 9.7401 mph is 4.3542 m/s; the m/s line reads 1.3542 (one digit off).
    assert leo["table3_4.V_y0_mph"] == pytest.approx(4.3542, abs=5e-5)
    assert leo["table3_4.V_y0_mph"] - leo["table3_4.V_y0_printed"] == pytest.approx(3.0, abs=1e-4)
    assert leo["table2_4.top_speed"] == pytest.approx(leo["table3_4.V_y0_mph"], abs=5e-3)


@pytest.mark.parametrize("table, groups", [("table4_1", ("no_encoders", "encoders")),
                                           ("table4_2", ("ts0_5", "ts0_2"))])
def test_improvement_rates(leo: dict, table: str, groups: tuple[str, str]) -> None:
    # 'Average Improvement Rate' = 100 (1 - mean(after) / mean(before)), means over the
    # printed min and max: confirms which cells belong to which column.
    for state in ("xdot", "ydot", "phidot", "x", "y", "phi"):
        means = []
        for g in groups:
            cells = [leo.get(f"{table}.{g}.{state}.{b}") for b in ("min", "max")]
            means.append(np.mean([c for c in cells if c is not None]))
        rate = 100.0 * (1.0 - means[1] / means[0])
        assert rate == pytest.approx(leo[f"{table}.improvement.{state}"], abs=0.06), state


@pytest.mark.parametrize("enc", ["no_encoders", "encoders"])
def test_table4_1_xdot_from_phi_and_phidot(leo: dict, enc: str) -> None:
    # Section 4.2.1: sigma_xdot = |V s_phi - L_A s_phidot| (the thesis puts s_phidot s_phi
    # off the diagonal), C at the back (L_A = 0.2032) and front (L_A = 0.2032 - L), with
    # V = 9.7401 mph = 4.3542 m/s.
    v = leo["table3_4.V_y0_mph"]
    s_phi, s_pd = leo[f"table4_1.{enc}.phi.max"], leo[f"table4_1.{enc}.phidot.max"]
    la_back = leo["table3_4.L_A"]
    la_front = la_back - leo["table3_4.L"]
    xd = sorted(abs(v * s_phi - la * s_pd) for la in (la_back, la_front))
    assert xd[0] == pytest.approx(leo[f"table4_1.{enc}.xdot.min"], abs=5e-4)
    assert xd[1] == pytest.approx(leo[f"table4_1.{enc}.xdot.max"], abs=5e-4)


def test_cross_track_text_agrees_with_tables(leo: dict) -> None:
    assert leo["table4_2.ts0_2.x.max"] < leo["closed_loop.ts0_2.x_avg"]
    mean05 = (leo["table4_2.ts0_5.x.min"] + leo["table4_2.ts0_5.x.max"]) / 2
    assert mean05 == pytest.approx(leo["closed_loop.ts0_5.x_avg"], abs=0.02)
    assert leo["table4_1.no_encoders.x.min"] == pytest.approx(leo["gps.sigma"])


# --------------------------------------------------------------------------- HOMER spot values
def test_homer_spot_values(hom: dict) -> None:
    assert hom["homer.table4.xy.Kp"] == 53 and hom["homer.table4.psi.Ku"] == 110
    assert hom["homer.table3.latency_0_24.Kd"] == 4.5
    assert hom["homer.table1.velocity"] == 0.228
    assert hom["homer.target.position"] == 0.01 and hom["homer.target.orientation"] == 0.01
    assert hom["homer.table2.psi"] == pytest.approx(np.radians(0.0167))
    assert hom["homer.table2.xy"] == pytest.approx(3e-4)


@pytest.mark.parametrize("axis", ["xy", "psi"])
def test_table_iv_follows_ziegler_nichols(hom: dict, axis: str) -> None:
    # eq. 6.11 with P_U = 0.6 s and f = 50 Hz, to the printed precision.
    ku, kp, ki, kd = (hom[f"homer.table4.{axis}.K{g}"] for g in "upid")
    pu, f = hom["homer.pid.P_U"], hom["homer.pid.f"]
    assert kp == pytest.approx(hom["homer.zn.Kp_over_Ku"] * ku, abs=0.5)
    assert ki == pytest.approx(hom["homer.zn.Ki_times_PU_f_over_Kp"] * kp / (pu * f), abs=0.05)
    assert kd == pytest.approx(hom["homer.zn.Kd_over_Kp_PU"] * kp * pu, abs=0.05)


def test_homer_latency_is_six_controller_steps(hom: dict) -> None:
    assert hom["homer.latency"] == pytest.approx(hom["homer.latency_steps"]
                                                 / hom["homer.sim_controller_rate"])


def test_homer_motor_constants_consistent(hom: dict) -> None:
    # K_e and K_t of one motor must agree in SI (erratum H4).
    assert hom["homer.motor.K_v"] == pytest.approx(0.08671, abs=1e-5)
    assert hom["homer.motor.K_t"] == pytest.approx(hom["homer.motor.K_v"], rel=1e-3)
