"""Scoring lens models on a common image set (images/scoring.py) and the image-based team weights."""
import json

import numpy as np
import pytest

from hilens_infer.cosmology import Cosmology
from hilens_infer.errors import InputError
from hilens_infer.lens import ImageCatalogue, MultipleImage
from hilens_infer.images import common_image_set, image_weights, score_models
from hilens_infer.lens.deflection_map import read_hff_maps, write_hff_maps
from hilens_infer.lens.parametric import parse_lens_spec

RA0, DEC0, ZL = 342.18, -44.53, 0.35
THETA_E, CORE = 10.0, 1.0     # arcsec, D_LS/D_S = 1: a cored isothermal sphere (a singular one fails the
                              # map reader's curl check at its centre)
SPEC = f"sie:theta_e={THETA_E},q=1,core={CORE},ra={RA0},dec={DEC0}"
COSMO = Cosmology.planck15()
# (id, z, radius of image a (arcsec), direction deg): image a outside the Einstein ring, b its counter-image
SOURCES = (("1", 1.2, 7.0, 80.0), ("2", 2.5, 8.0, 100.0), ("3", 4.0, 9.0, 270.0))


def _exact_images(lens, sources=SOURCES):
    """Image a at a chosen radius, its source beta = theta - (D_LS/D_S) alpha (exact), and the counter-image
    b on the same line through the (circular) lens, solved to 1e-12" (a circular lens maps a line through
    its centre onto itself: Schneider, Ehlers & Falco 1992, Sect. 8.1)."""
    from scipy.optimize import brentq

    out = []
    for sid, z, ra_, phi in sources:
        e = float(COSMO.lens_efficiency(ZL, z))
        u = np.array([np.cos(np.radians(phi)), np.sin(np.radians(phi))])

        def radial(t):   # beta along u of the image-plane point t u
            ax, ay = lens.deflection_arcsec(np.array([t * u[0]]), np.array([t * u[1]]))
            return t - e * float(np.asarray(ax)[0] * u[0] + np.asarray(ay)[0] * u[1])

        b = radial(ra_)
        tb = brentq(lambda t: radial(t) - b, -ra_ - 5.0, -1.5 * CORE, xtol=1e-12)
        for k, r in (("a", ra_), ("b", tb)):
            ra, dec = lens.frame.to_radec(r * u[0], r * u[1])
            out.append(MultipleImage(f"{sid}.{k}", float(ra), float(dec), 0.5, 0.5, 0.0, z, 25.0, 0))
    return out


@pytest.fixture(scope="module")
def lens_pair(tmp_path_factory):
    """The analytic cored isothermal sphere and the same lens written as (and read back from) HFF maps of 0.25"
    pixels, 60" wide, centred 25" East of the lens (the map spans x = -5" to 55")."""
    lens = parse_lens_spec(SPEC, z_lens=ZL, name="ci-analytic")
    files = write_hff_maps(lens, tmp_path_factory.mktemp("ci"), prefix="ci", pixel_arcsec=0.25, size_arcsec=60.0,
                           centre=tuple(float(v) for v in lens.frame.to_radec(25.0, 0.0)))
    fmap = read_hff_maps(files["x-arcsec-deflect"], files["y-arcsec-deflect"], z_lens=ZL, name="ci-map")
    return lens, fmap


def test_exact_images_score_zero_through_the_map_and_outside_images_are_reported(lens_pair):
    lens, fmap = lens_pair
    ims = _exact_images(lens)
    # a fourth system with one image West of the map (x = -9"): it must be reported, not silently dropped
    ims += _exact_images(lens, (("4", 4.0, 9.0, 180.0),))
    tab = score_models([lens, fmap], ImageCatalogue("<ci>", ims), cosmology=COSMO, pixel_arcsec=0.5)
    ana, mp = tab.row("ci-analytic"), tab.row("ci-map")
    assert (ana.n_outside_footprint, mp.n_outside_footprint) == (0, 1)
    excl = dict(tab.image_set.excluded)
    assert "outside the footprint of ci-map" in excl["4.a"] and "4" in excl
    for r in (ana, mp):
        assert (r.n_systems, r.n_images, r.n_not_reproduced) == (3, 6, 0)
    # analytic: exact (Newton to 1e-7"); map: bilinear interpolation of alpha, |d alpha| <= h^2/8 |alpha''|
    # ~ 0.25^2/8 * theta_E / r^2 <= 1e-3" at r >= 3" (scaled by mu <~ 5 in the image plane)
    assert ana.rms_source_arcsec < 1e-6 and ana.rms_image_arcsec < 1e-5
    assert mp.rms_source_arcsec < 5e-3 and mp.rms_image_arcsec < 2e-2
    assert mp.chi2_pos == pytest.approx(6 * mp.rms_image_arcsec ** 2 / 0.5 ** 2)


def test_a_displaced_image_is_not_reproduced_and_costs_weight(lens_pair):
    lens, _ = lens_pair
    ims = _exact_images(lens)
    good = score_models([lens], ImageCatalogue("<ci>", ims), cosmology=COSMO).rows[0]
    # move image 2.a by 15" across the line of sight: the barycentre shares the miss between the pair (6" gives
    # 2.6" and 2.0"), so at least one image has no predicted image within 3"
    bad_ims = list(ims)
    i = next(k for k, im in enumerate(ims) if im.id == "2.a")
    x, y = lens.frame.to_offsets(ims[i].ra_deg, ims[i].dec_deg)
    ra, dec = lens.frame.to_radec(float(x) + 15.0 * np.sin(np.radians(100)), float(y) - 15.0 * np.cos(np.radians(100)))
    bad_ims[i] = MultipleImage("2.a", float(ra), float(dec), 0.5, 0.5, 0.0, ims[i].z, 25.0, 0)
    bad = score_models([lens], ImageCatalogue("<ci>", bad_ims), cosmology=COSMO).rows[0]
    assert good.n_not_reproduced == 0 and bad.n_not_reproduced >= 1
    assert bad.rms_image_all_arcsec >= 3.0 / np.sqrt(6) > good.rms_image_all_arcsec
    assert bad.rms_source_arcsec > 0.5


def test_image_weights_properties():
    s = np.array([0.6, 0.9, 1.8, 0.7])
    w = image_weights(s)
    assert w.sum() == pytest.approx(1.0) and np.all(w > 0)
    assert list(np.argsort(-w)) == list(np.argsort(s))                  # ordering follows the fit quality
    assert w[0] / w[2] == pytest.approx((1.8 / 0.6) ** 2)               # inverse variance
    for m in ("inverse-variance", "tempered", "equal"):
        wm = image_weights(s, m)
        assert wm.sum() == pytest.approx(1.0)
        assert np.allclose(image_weights(3.7 * s, m), wm)               # units / common scale
        perm = [2, 0, 3, 1]
        assert np.allclose(image_weights(s[perm], m), wm[perm])         # model order
    assert np.allclose(image_weights(np.full(3, 0.8)), 1 / 3)
    assert np.all(np.diff(image_weights(np.sort(s), "tempered")) < 0)
    # the raw likelihood with 0.5" errors hands one model (nearly) everything; inverse variance does not
    from hilens_infer.images import ModelScore

    rows = [ModelScore(f"m{k}", None, None, "-", 20, 55, 0, 0.5, v, v, 0, 55 * v ** 2 / 0.25, [])
            for k, v in enumerate((0.6, 0.8))]
    assert image_weights(rows, "likelihood")[1] < 1e-6 < 0.3 < image_weights(rows)[1]
    with pytest.raises(InputError, match="no finite positive"):
        image_weights([0.5, float("nan")])
    with pytest.raises(InputError, match="different image sets"):
        image_weights([rows[0], ModelScore("x", None, None, "-", 20, 50, 0, 0.5, 1.0, 1.0, 0, 1.0, [])])
    with pytest.raises(InputError, match="method must be one of"):
        image_weights(s, "bayes")


def test_cli_scores_an_analytic_model_on_a_catalogue_file(tmp_path, capsys):
    from hilens_infer.cli.lens import main

    spec = SPEC + f",z={ZL}"
    lens = parse_lens_spec(spec)
    cat = tmp_path / "ci.cat"
    cat.write_text("".join(f"{im.id} {im.ra_deg:.9f} {im.dec_deg:.9f} 0.5 0.5 0 {im.z} 25\n"
                           for im in _exact_images(lens)))
    assert main(["check-images", spec, str(cat), "--cosmology", "planck15", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    (row,) = d["models"]
    assert (row["n_systems"], row["n_images"], row["n_not_reproduced"]) == (3, 6, 0)
    assert row["rms_image_arcsec"] < 1e-4 and d["weights"]["inverse-variance"] == {row["model"]: 1.0}
    with pytest.raises(InputError, match="--z-from is for one Lenstool model"):
        main(["check-images", spec, str(cat), "--z-from", str(cat)])


def test_common_image_sets_keep_spectroscopic_systems_only(shared_data):
    s = common_image_set("abells1063")
    assert (s.n_systems, s.n_images) == (20, 55)                          # Caminha 2016 v2: 55 spectroscopic
    assert {i for i, _ in s.excluded} == {"50", "51"}                      # z fitted (z_m_limit), z = 0 in the file
    a = common_image_set("abell370")
    assert {"8", "11", "114", "122"} <= {i for i, _ in a.excluded}         # z_m_limit in best.par
    assert not {"8", "11", "114", "122"} & set(a.redshifts)
    with pytest.raises(InputError, match="no default image set"):
        common_image_set("macs0416")
    with pytest.raises(InputError, match="neither a catalogue file nor a lens descriptor"):
        common_image_set("abells1063", images="no-such.cat")


@pytest.mark.slow
def test_williams_s1063_on_the_common_set(shared_data):
    """The Williams v4 S1063 map on the Caminha 2016 spectroscopic set (all 55 images lie inside its map).

    Measured (session of issue 10): rms_source 0.602", rms_image 0.698" over 51 reproduced images, 4 not
    reproduced within 3". GRALE fits image positions in the source plane, so its source-plane rms is the
    comparable figure: 0.4-0.8" brackets the measurement by +-30 % (interpolation and cosmology choices
    move it by a few per cent)."""
    tab = score_models(["abells1063-williams-v4"], "abells1063-caminha2016")
    (r,) = tab.rows
    assert (r.n_systems, r.n_images, r.n_outside_footprint) == (20, 55, 0)
    assert 0.4 < r.rms_source_arcsec < 0.8
    assert 0.4 < r.rms_image_arcsec < 1.0 and r.n_not_reproduced <= 6
