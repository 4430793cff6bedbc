"""Bad inputs raise calcmesh.Error subclasses whose messages say what is wrong."""

import numpy as np
import pytest

import calcmesh


@pytest.fixture(scope="module")
def small():
    return calcmesh.phantom(size=64, spacing=2.5)


def test_the_error_classes_form_one_hierarchy():
    for cls in (calcmesh.InputError, calcmesh.ConfigError, calcmesh.MeshingError):
        assert issubclass(cls, calcmesh.Error) and issubclass(cls, Exception)


def test_a_2d_image_is_refused_naming_its_shape(small):
    with pytest.raises(calcmesh.InputError, match=r"3-D array.*\(64, 64\)"):
        calcmesh.calcify(small["image"][:, :, 0], small["affine"], heart=small["heart"])


def test_a_nan_affine_is_refused_naming_the_entry(small):
    affine = small["affine"].copy()
    affine[1, 3] = np.nan
    with pytest.raises(calcmesh.InputError, match=r"non-finite.*\(1, 3\)"):
        calcmesh.calcify(small["image"], affine, heart=small["heart"])


def test_an_affine_of_the_wrong_shape_is_refused(small):
    with pytest.raises(calcmesh.InputError, match=r"4 x 4.*\(3, 3\)"):
        calcmesh.calcify(small["image"], np.eye(3), heart=small["heart"])


@pytest.mark.parametrize("dtype", [np.complex64, object, "U3"])
def test_an_image_of_a_non_real_dtype_is_refused_naming_it(small, dtype):
    image = small["image"].astype(dtype)
    with pytest.raises(calcmesh.InputError, match="dtype"):
        calcmesh.calcify(image, small["affine"], heart=small["heart"])


def test_nan_voxels_are_refused_with_the_first_one(small):
    image = small["image"].copy()
    image[3, 4, 5] = np.nan
    with pytest.raises(calcmesh.InputError, match=r"1 voxel\(s\) are NaN.*\(3, 4, 5\)"):
        calcmesh.calcify(image, small["affine"], heart=small["heart"])


def test_integer_and_float64_images_are_accepted_as_hu(small):
    a = calcmesh.calcify(small["image"].astype(np.int16), small["affine"], heart=small["heart"], progress=False)
    b = calcmesh.calcify(small["image"].astype(np.float64), small["affine"], heart=small["heart"], progress=False)
    assert np.array_equal(a.mesh.points, b.mesh.points)


def test_an_unknown_config_key_is_refused_with_its_path(small):
    with pytest.raises(calcmesh.ConfigError, match="`mesh.backgroud`"):
        calcmesh.calcify(**small, config={"mesh": {"backgroud": {}}})


def test_an_out_of_range_config_value_names_table_and_key(small):
    with pytest.raises(calcmesh.ConfigError, match=r"\[mesh\].*iterations"):
        calcmesh.calcify(**small, config={"mesh": {"opt": {"iterations": 1000000000}}})


def test_a_config_dict_is_applied(small):
    r = calcmesh.calcify(**small, config={"mesh": {"remesh": {"enabled": False}}}, progress=False)
    assert "enabled = false" in r.config_toml.split("[mesh.remesh]")[1].split("[")[0]


def test_a_missing_heart_file_is_an_input_error_naming_it(small, tmp_path):
    missing = tmp_path / "nope.inp"
    with pytest.raises(calcmesh.InputError, match="nope.inp"):
        calcmesh.calcify(small["image"], small["affine"], heart=missing)


def test_a_heart_outside_the_image_is_an_input_error_from_the_pipeline(small):
    affine = small["affine"].copy()
    affine[:3, 3] += 1000.0
    with pytest.raises(calcmesh.InputError, match="stage check_inputs failed.*does not overlap"):
        calcmesh.calcify(small["image"], affine, heart=small["heart"], progress=False)
