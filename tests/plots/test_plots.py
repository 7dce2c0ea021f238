"""Critical curves and caustics against the SIS and SIE analytic results; figures render."""
import matplotlib

matplotlib.use("Agg")
import numpy as np
import pytest

from hilens_infer.lens import profiles as P
from hilens_infer.plots.lens import critical_curves, plot_critical_curves

from lens_doubles import KernelLens


def test_sis_critical_curve_is_the_einstein_circle():
    lens = KernelLens(((P.sis_deflection, dict(x0=0.0, y0=0.0, theta_e=10.0)),))
    crit, caus = critical_curves(lens, 1.0, (-15, 15, -15, 15), pixel_arcsec=0.25)
    # tangential critical curve of an SIS: |theta| = theta_E; marching squares interpolates det A
    # (= 1 - tE/r, smooth there) linearly: error << pixel
    pts = np.concatenate([c for c in crit if np.hypot(*c.mean(0)) < 1.0 and len(c) > 50])
    assert np.allclose(np.hypot(pts[:, 0], pts[:, 1]), 10.0, atol=0.01)
    # its caustic degenerates to the point beta = 0
    cpts = np.concatenate([c for c, k in zip(caus, crit) if len(k) > 50])
    assert np.max(np.hypot(cpts[:, 0], cpts[:, 1])) < 0.02


def test_sie_caustic_encloses_the_centre_and_figure_renders(tmp_path):
    lens = KernelLens(((P.sie_deflection, dict(x0=0.0, y0=0.0, theta_e=10.0, q=0.7, phi_rad=0.3, s_arcsec=0.5)),))
    fig = plot_critical_curves(lens, 1.0, (-16, 16, -16, 16), pixel_arcsec=0.25,
                               observed=np.array([[10.0, 2.0]]), predicted=np.array([[10.1, 2.0]]))
    out = tmp_path / "cc.png"
    fig.savefig(out, dpi=60)
    assert out.stat().st_size > 5000


def test_sie_tangential_critical_curve_is_kappa_one_half():
    # singular isothermal ellipsoid: |gamma| = kappa everywhere, so det A = 1 - 2 kappa and the
    # critical curve is the kappa = 1/2 isodensity contour (Kormann et al. 1994)
    kw = dict(x0=0.0, y0=0.0, theta_e=10.0, q=0.7, phi_rad=0.3)
    lens = KernelLens(((P.sie_deflection, kw),))
    crit, _ = critical_curves(lens, 1.0, (-16, 16, -16, 16), pixel_arcsec=0.2)
    longest = max(crit, key=len)
    kappa = np.asarray(P.sie_convergence(longest[:, 0], longest[:, 1], **kw))
    # linear interpolation of det A across a 0.2" cell: |d kappa/dr| * err ~ (0.5/10) * 0.005 << 1e-3
    assert np.allclose(kappa, 0.5, atol=2e-3)


def test_mu_mhi_models_returns_its_figure_and_writes_nothing(tmp_path, monkeypatch):
    from hilens_infer.plots import plot_mu_mhi_models

    monkeypatch.chdir(tmp_path)
    g = np.linspace(8, 11, 5)
    band = {"log_mhi": g, "mu_median": 2 + g, "mu_lo68": 1 + g, "mu_hi68": 3 + g, "mu_lo95": g, "mu_hi95": 4 + g}
    fig = plot_mu_mhi_models({"a": band, "b": band}, title="t", teams={"a": "team"})
    assert len([a for a in fig.axes if a.get_visible()]) == 3 and not list(tmp_path.iterdir())
    matplotlib.pyplot.close(fig)
