"""Loop analysis in the field's terms: margins, crossover, bandwidth, sensitivity,
frequency response, and the export to python-control / SciPy."""

import math

import numpy as np
import piezo_smc as ps
import pytest
from conftest import run_cli
from piezo_smc import analysis as an

# The default config has [pid], [learning.controller] and [observer_model].
LOOPS = set(an.LOOPS) | set(an.PID_LOOPS) | set(an.LEARNING_LOOPS) | set(an.STIFFENED_LOOPS)


def test_margins_are_consistent_with_the_frequency_response(default_config):
    a = default_config.analysis()
    fr = default_config.frequency_response(np.geomspace(0.01, 0.5 / default_config.sample_time_s, 4001))
    assert set(fr) == LOOPS
    for name, r in a.items():
        s = fr[name]
        lz = s["open_loop"]
        np.testing.assert_allclose(s["sensitivity"], 1 / (1 + lz))
        np.testing.assert_allclose(s["complementary_sensitivity"], lz / (1 + lz))
        # The modulus margin is min |1 + L| on the same grid; the sensitivity peak its inverse.
        assert r["modulus_margin"] == pytest.approx(np.min(np.abs(1 + lz)), rel=1e-9), name
        assert r["sensitivity_peak"] == pytest.approx(1 / r["modulus_margin"]), name
        if math.isfinite(r["crossover_hz"]):
            lc = default_config.frequency_response([r["crossover_hz"]])[name]["open_loop"][0]
            assert abs(lc) == pytest.approx(1.0, abs=5e-3), name
            assert r["phase_margin_deg"] <= 180 - abs(math.degrees(np.angle(lc))) + 0.5, name
        if math.isfinite(r["bandwidth_hz"]):
            t = default_config.frequency_response([r["bandwidth_hz"]])[name]["complementary_sensitivity"][0]
            assert abs(t) == pytest.approx(1 / math.sqrt(2), abs=5e-3), name
    # The main loops have a crossover and a positive phase margin; the position loop a
    # bandwidth (the observer's |L/(1+L)| stays above -3 dB up to Nyquist: NaN).
    for name in ("observer", "position"):
        assert 0 < a[name]["crossover_hz"] < 0.5 / default_config.sample_time_s
        assert 0 < a[name]["phase_margin_deg"] < 180
    assert a["position"]["crossover_hz"] < a["position"]["bandwidth_hz"] < 0.5 / default_config.sample_time_s
    # Compensated loops now have margins too (broken at the command).
    assert math.isfinite(a["small_signal_compensated_position"]["modulus_margin"])


def test_frequency_response_errors(default_config):
    nyq = 0.5 / default_config.sample_time_s
    with pytest.raises(ValueError, match="Nyquist"):
        default_config.frequency_response([1.0, 2 * nyq])
    with pytest.raises(ValueError, match="Nyquist"):
        default_config.frequency_response([0.0])
    with pytest.raises(ValueError, match="finite"):
        default_config.frequency_response([float("nan")])
    fr = default_config.frequency_response()
    assert len(fr["observer"]["frequency_hz"]) == 400 and fr["observer"]["open_loop"].dtype == np.complex128


def test_transfer_functions_scipy(default_config):
    from scipy import signal

    tfs = an.transfer_functions(default_config, backend="scipy")
    assert set(tfs) == LOOPS
    ts = default_config.sample_time_s
    f = np.array([5.0, 200.0, 2000.0])
    fr = default_config.frequency_response(f)
    for name, sys in tfs.items():
        assert isinstance(sys, signal.dlti) and sys.dt == ts
        _, h = signal.dfreqresp(sys, w=2 * np.pi * f * ts)
        np.testing.assert_allclose(h, fr[name]["open_loop"], rtol=1e-6, atol=1e-12)
    with pytest.raises(ValueError, match="unknown backend"):
        an.transfer_functions(default_config, backend="matlab")


def test_transfer_functions_python_control(default_config):
    control = pytest.importorskip("control")
    tfs = an.transfer_functions(default_config, backend="control")
    ts = default_config.sample_time_s
    a = default_config.analysis()
    for name in ("observer", "position"):
        sys = tfs[name]
        assert isinstance(sys, control.TransferFunction) and sys.dt == ts
        # python-control's own margins agree with the Rust analysis.
        gm, pm, _wpc, wgc = control.margin(sys)
        assert wgc / (2 * np.pi) == pytest.approx(a[name]["crossover_hz"], rel=2e-3), name
        assert pm == pytest.approx(a[name]["phase_margin_deg"], abs=0.5), name
        # The closed loop's poles from python-control are the analysis' poles.
        cl = control.feedback(sys, 1)
        assert max(abs(np.asarray(cl.poles()))) == pytest.approx(a[name]["spectral_radius"], rel=1e-6), name


def test_analyze_plot(tmp_path):
    out = tmp_path / "bode.png"
    p = run_cli("analyze", "--plot", str(out))
    assert p.returncode == 0, p.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "PM deg" in p.stdout and "BW Hz" in p.stdout
    m = an.margins(ps.Config.default())
    assert set(m) == LOOPS and m["observer"]["gain_margin_db"] > 0
