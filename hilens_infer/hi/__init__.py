"""HI disks: scaling relations (:mod:`.scaling`); Obreschkow profile, r_d solver, sky projection (:mod:`.disk`);
rotation curve, BTFR flat speed, dispersion and velocity conventions (:mod:`.kinematics`)."""
from .disk import (
    DEFAULT_R_C,
    Q_MIN,
    DiskConstants,
    HIDisk,
    as_written_mass_ratio,
    disk_constants,
    max_log_dhi_offset,
    profile_norm,
    projected_surface_density,
    sigma_hi_as_written_msun_per_kpc2,
    sigma_hi_msun_per_kpc2,
    solve_rd_kpc,
    solve_rd_kpc_numpy,
    surface_density_from_constants,
)
from .kinematics import (
    LELLI2019,
    SIGMA_HI_KMS,
    BaryonicTullyFisher,
    DiskKinematics,
    disk_kinematics,
    log_baryonic_mass,
    observed_frequency_mhz,
    vflat_kms,
)
from .scaling import (
    MADDOX2015,
    WANG16_SCATTER_DEX,
    MaddoxRelation,
    h2_hi_ratio,
    hi_diameter_kpc,
    maddox_log_mhi,
)

__all__ = [
    "DEFAULT_R_C", "Q_MIN", "DiskConstants", "HIDisk", "as_written_mass_ratio", "disk_constants",
    "max_log_dhi_offset", "profile_norm", "projected_surface_density", "sigma_hi_as_written_msun_per_kpc2",
    "sigma_hi_msun_per_kpc2", "solve_rd_kpc", "solve_rd_kpc_numpy", "surface_density_from_constants",
    "LELLI2019", "SIGMA_HI_KMS", "BaryonicTullyFisher", "DiskKinematics", "disk_kinematics", "log_baryonic_mass",
    "observed_frequency_mhz", "vflat_kms",
    "MADDOX2015", "WANG16_SCATTER_DEX", "MaddoxRelation", "h2_hi_ratio", "hi_diameter_kpc", "maddox_log_mhi",
]
