"""Volume and mesh readers: round trips per format preserving voxels and affine."""
from __future__ import annotations

import locale

import nibabel as nib
import numpy as np
import pytest
import SimpleITK as sitk
import tifffile
import trimesh
from scipy.spatial.transform import Rotation

from core.errors import InputError, OutputExistsError
from core.io.meshes import read_mesh, write_mesh
from core.io.volumes import read_volume, write_volume_nifti
from core.geometry.volume import Volume


def _voxels(shape=(7, 5, 4), seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(-1000, 1500, size=shape).astype(np.float32)


def _affine(seed=0, shear=True) -> np.ndarray:
    rng = np.random.default_rng(seed)
    A = np.eye(4)
    A[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix() @ np.diag([0.4, 0.55, 0.7])
    if shear:
        A[0, 1] += 0.05  # non-orthogonal: only the sform can carry it
    A[:3, 3] = [-31.5, 12.25, 104.0]
    return A


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
@pytest.mark.parametrize("shear", [False, True])
def test_nifti_round_trip_non_diagonal_affine(tmp_path, suffix, shear):
    vol = Volume(_voxels(), _affine(shear=shear))
    p = tmp_path / f"femur{suffix}"
    write_volume_nifti(p, vol)
    back = read_volume(p)
    np.testing.assert_array_equal(back.voxels_hu, vol.voxels_hu)
    np.testing.assert_allclose(back.T_model_from_voxel, vol.T_model_from_voxel, atol=1e-5)
    # The model frame is exactly nibabel's affine (not SimpleITK's LPS).
    np.testing.assert_array_equal(back.T_model_from_voxel, nib.load(str(p)).affine)
    with pytest.raises(OutputExistsError):
        write_volume_nifti(p, vol)


def test_nifti_from_nibabel_with_scaling_is_hu(tmp_path):
    raw = np.arange(24, dtype=np.int16).reshape(2, 3, 4)
    img = nib.Nifti1Image(raw, np.diag([0.5, 0.5, 1.0, 1.0]))
    img.header.set_slope_inter(2.0, -1024.0)
    nib.save(img, str(tmp_path / "s.nii.gz"))
    v = read_volume(tmp_path / "s.nii.gz")
    np.testing.assert_allclose(v.voxels_hu, raw * 2.0 - 1024.0)
    np.testing.assert_allclose(v.spacing_mm, [0.5, 0.5, 1.0])


def _sitk_image(data_ijk: np.ndarray, spacing, origin, direction) -> sitk.Image:
    img = sitk.GetImageFromArray(np.transpose(data_ijk, (2, 1, 0)).copy())  # (z, y, x)
    img.SetSpacing([float(s) for s in spacing])
    img.SetOrigin([float(o) for o in origin])
    img.SetDirection([float(d) for d in np.asarray(direction).reshape(9)])
    return img


@pytest.mark.parametrize("suffix", [".nrrd", ".mha", ".mhd"])
def test_itk_formats_round_trip_physical_frame(tmp_path, suffix):
    data = _voxels(seed=1)
    D = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    sp, org = (0.4, 0.55, 0.7), (-10.0, 20.0, 5.5)
    p = tmp_path / f"tibia{suffix}"
    sitk.WriteImage(_sitk_image(data, sp, org, D), str(p))
    v = read_volume(p)
    np.testing.assert_array_equal(v.voxels_hu, data)
    A = np.eye(4)
    A[:3, :3] = D @ np.diag(sp)
    A[:3, 3] = org
    np.testing.assert_allclose(v.T_model_from_voxel, A, atol=1e-6)
    # A voxel's model position is SimpleITK's physical point of the same index.
    img = sitk.ReadImage(str(p))
    np.testing.assert_allclose(v.voxel_to_model(np.array([[3, 1, 2]]))[0],
                               img.TransformIndexToPhysicalPoint((3, 1, 2)), atol=1e-6)


def test_dicom_series_folder(tmp_path):
    data = _voxels(shape=(6, 5, 4), seed=2).astype(np.int16)
    sp, org = (0.5, 0.6, 1.25), (-40.0, 12.0, 300.0)
    img = _sitk_image(data, sp, org, np.eye(3))
    d = tmp_path / "dicom"
    d.mkdir()
    saved_locale = locale.setlocale(locale.LC_ALL)  # GDCM's writer switches it to "C"
    w = sitk.ImageFileWriter()
    w.KeepOriginalImageUIDOn()
    series_uid = "1.2.826.0.1.3680043.2.1125.1.42"
    for k in range(img.GetDepth()):
        s = img[:, :, k]
        pos = img.TransformIndexToPhysicalPoint((0, 0, k))
        for tag, val in [("0008|0060", "CT"), ("0020|000e", series_uid), ("0020|000d", series_uid + ".9"),
                         ("0008|0018", f"{series_uid}.{k + 1}"), ("0020|0013", str(k + 1)),
                         ("0020|0032", "\\".join(f"{x:.4f}" for x in pos)),
                         ("0020|0037", "1\\0\\0\\0\\1\\0"), ("0018|0050", f"{sp[2]}"),
                         ("0028|1052", "0"), ("0028|1053", "1")]:
            s.SetMetaData(tag, val)
        w.SetFileName(str(d / f"slice{k:03d}.dcm"))
        w.Execute(s)
    locale.setlocale(locale.LC_ALL, saved_locale)
    v = read_volume(d)
    np.testing.assert_array_equal(v.voxels_hu, data.astype(np.float32))
    np.testing.assert_allclose(v.spacing_mm, sp, atol=1e-4)
    np.testing.assert_allclose(v.T_model_from_voxel[:3, 3], org, atol=1e-3)


def test_multipage_tiff_needs_voxel_size(tmp_path):
    data = np.random.default_rng(3).integers(0, 65535, size=(5, 6, 7)).astype(np.uint16)  # (i, j, k)
    pages = np.transpose(data, (2, 1, 0))  # (k pages, rows j, columns i)
    tifffile.imwrite(str(tmp_path / "bone.tif"), pages, photometric="minisblack")
    with pytest.raises(InputError) as ei:
        read_volume(tmp_path / "bone.tif")
    assert "bone.tif" in str(ei.value) and "voxel_size_mm" in str(ei.value)
    v = read_volume(tmp_path / "bone.tif", voxel_size_mm=(0.3, 0.3, 0.6))
    np.testing.assert_array_equal(v.voxels_hu, data.astype(np.float32))
    np.testing.assert_allclose(v.T_model_from_voxel, np.diag([0.3, 0.3, 0.6, 1.0]))
    with pytest.raises(InputError, match="positive"):
        read_volume(tmp_path / "bone.tif", voxel_size_mm=(0.3, 0.0, 0.6))


def test_mask_on_same_grid(tmp_path):
    A = _affine(seed=4, shear=False)
    data = _voxels(seed=4)
    write_volume_nifti(tmp_path / "v.nii.gz", Volume(data, A))
    m = np.zeros(data.shape, np.float32)
    m[2:5, 1:3, 1:3] = 3
    write_volume_nifti(tmp_path / "m.nii.gz", Volume(m, A))
    v = read_volume(tmp_path / "v.nii.gz", mask_path=tmp_path / "m.nii.gz")
    assert v.mask.dtype == bool and v.mask.sum() == 3 * 2 * 2 and v.mask[3, 2, 2]
    A2 = A.copy()
    A2[0, 3] += 1.0
    write_volume_nifti(tmp_path / "m2.nii.gz", Volume(m, A2))
    with pytest.raises(InputError, match="m2.nii.gz"):
        read_volume(tmp_path / "v.nii.gz", mask_path=tmp_path / "m2.nii.gz")


def test_volume_errors_name_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_volume(tmp_path / "none.nii.gz")
    (tmp_path / "junk.nii.gz").write_bytes(b"not a nifti")
    with pytest.raises(InputError, match="junk.nii.gz"):
        read_volume(tmp_path / "junk.nii.gz")
    (tmp_path / "x.vol").write_bytes(b"?")
    with pytest.raises(InputError, match="unsupported"):
        read_volume(tmp_path / "x.vol")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no DICOM series"):
        read_volume(tmp_path / "empty")
    nib.save(nib.Nifti1Image(np.zeros((3, 4), np.float32), np.eye(4)), str(tmp_path / "flat.nii"))
    with pytest.raises(InputError, match="3-D"):
        read_volume(tmp_path / "flat.nii")


# --- meshes ---------------------------------------------------------------

@pytest.mark.parametrize("suffix", [".stl", ".ply", ".obj"])
def test_mesh_round_trip(tmp_path, suffix):
    m = trimesh.creation.icosphere(subdivisions=2, radius=12.5)
    m.apply_translation([10.0, -20.0, 30.0])
    p = tmp_path / f"femur{suffix}"
    write_mesh(p, m)
    back = read_mesh(p)
    assert len(back.faces) == len(m.faces) and back.is_watertight
    # Same surface: every vertex of one is a vertex of the other.
    d = np.linalg.norm(back.vertices[:, None, :] - m.vertices[None], axis=2).min(axis=1)
    assert d.max() < 1e-4  # STL stores float32
    assert abs(back.volume - m.volume) / m.volume < 1e-5
    with pytest.raises(OutputExistsError):
        write_mesh(p, m)


def test_mesh_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_mesh(tmp_path / "none.stl")
    (tmp_path / "empty.stl").write_text("solid empty\nendsolid empty\n")
    with pytest.raises(InputError, match="empty.stl"):
        read_mesh(tmp_path / "empty.stl")
    (tmp_path / "m.vtk").write_text("x")
    with pytest.raises(InputError, match="unsupported"):
        read_mesh(tmp_path / "m.vtk")


# --- rescale, offset and flip (TIFF stacks of a CT) ---------------------------------------

def _tiff(path, data_ijk: np.ndarray) -> None:
    tifffile.imwrite(str(path), np.transpose(data_ijk, (2, 1, 0)), photometric="minisblack")


def test_tiff_rescale_offset_flip(tmp_path):
    raw = np.zeros((5, 4, 3), np.uint16)
    raw[4, 1, 0] = 3000                      # stored column 4, row 1, page 0
    _tiff(tmp_path / "v.tif", raw)
    v = read_volume(tmp_path / "v.tif", voxel_size_mm=(0.5, 0.6, 0.7), rescale_slope=1.0, rescale_intercept=-1024.0)
    assert float(v.voxels_hu.min()) == -1024.0 and float(v.voxels_hu[4, 1, 0]) == 3000 - 1024
    v = read_volume(tmp_path / "v.tif", voxel_size_mm=(0.5, 0.6, 0.7), rescale_slope=2.0, rescale_intercept=-10.0,
                    offset_mm=(100.0, -50.0, 7.0), flip=(1, 0, 1))
    ijk = np.argwhere(v.voxels_hu == 5990)
    np.testing.assert_array_equal(ijk, [[0, 1, 2]])           # mirrored along x and z
    np.testing.assert_allclose(v.voxel_to_model(ijk)[0], [100.0, -50.0 + 0.6, 7.0 + 1.4])
    # the same point as the stored-index frame says (flips in the affine)
    from core.io.volumes import tiff_T_model_from_voxel
    T = tiff_T_model_from_voxel((5, 4, 3), (0.5, 0.6, 0.7), (1, 0, 1), (100.0, -50.0, 7.0))
    np.testing.assert_allclose((T @ [4, 1, 0, 1])[:3], v.voxel_to_model(ijk)[0])


def test_rescale_offset_flip_errors(tmp_path):
    write_volume_nifti(tmp_path / "v.nii", Volume(_voxels(), _affine(shear=False)))
    v = read_volume(tmp_path / "v.nii", rescale_slope=0.5, rescale_intercept=10.0)  # any format may be rescaled
    np.testing.assert_allclose(v.voxels_hu, _voxels() * 0.5 + 10.0, atol=1e-3)
    with pytest.raises(InputError, match="flip is for TIFF volumes only"):
        read_volume(tmp_path / "v.nii", flip=(1, 0, 0))
    with pytest.raises(InputError, match="offset_mm is for TIFF volumes only"):
        read_volume(tmp_path / "v.nii", offset_mm=(1.0, 0.0, 0.0))
    with pytest.raises(InputError, match="rescale_slope"):
        read_volume(tmp_path / "v.nii", rescale_slope=0.0)
    _tiff(tmp_path / "t.tif", np.zeros((3, 3, 3), np.uint16))
    with pytest.raises(InputError, match="flip must be"):
        read_volume(tmp_path / "t.tif", voxel_size_mm=(1, 1, 1), flip=(2, 0, 0))


def test_mesh_from_volume_is_closed_at_the_threshold():
    from core.io.meshes import mesh_from_volume
    hu = np.full((12, 10, 8), -1000.0, np.float32)
    hu[2:12, 3:7, 2:6] = 150.0                  # exactly at the threshold, touching the x edge of the crop
    A = np.diag([-0.5, 0.5, 0.75, 1.0])         # a mirrored affine
    m = mesh_from_volume(Volume(hu, A), 150.0)
    assert m.is_watertight and m.volume > 0
    # values exactly at the iso-value: the surface runs through the outer voxel centres (x = -0.5 i, i = 11 .. 2)
    np.testing.assert_allclose(m.bounds[:, 0], [-0.5 * 11, -0.5 * 2], atol=0.01)
    with pytest.raises(InputError, match="no voxel reaches"):
        mesh_from_volume(Volume(hu, A), 500.0)
