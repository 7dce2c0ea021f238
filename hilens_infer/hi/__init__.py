"""HI disks: scaling relations (:mod:`.scaling`); Obreschkow profile, r_d solver, sky projection (:mod:`.disk`)."""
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
    "MADDOX2015", "WANG16_SCATTER_DEX", "MaddoxRelation", "h2_hi_ratio", "hi_diameter_kpc", "maddox_log_mhi",
]
