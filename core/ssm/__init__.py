"""Statistical shape models of the femur and tibia: build (correspondence, GPA, PCA), lead-bead
co-registration of static biplane pairs, and two-phase reconstruction from them (seed paper 001)."""
from core.ssm.beads import co_register, detect_beads, pair_beads, read_bead_csv, rigid_between, triangulate
from core.ssm.model import ShapeModel, load_model, save_model
from core.ssm.pseudo_ct import pseudo_ct_from_mesh
from core.ssm.reconstruct import ReconOptions, ReconResult, StaticPair, reconstruct

__all__ = ["ShapeModel", "load_model", "save_model", "pseudo_ct_from_mesh", "ReconOptions", "ReconResult",
           "StaticPair", "reconstruct", "co_register", "detect_beads", "pair_beads", "read_bead_csv",
           "rigid_between", "triangulate"]
