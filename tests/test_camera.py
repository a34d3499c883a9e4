"""Camera: world space to view space, the lecture's OpenGL pitfall."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import difflight as dl


def _lookat_reference(eye, target, up):
    """gluLookAt written out in float64 NumPy, independently of the library."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    f = (target - eye) / np.linalg.norm(target - eye)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def test_look_at_matches_glulookat_and_maps_eye_to_origin():
    eye, target, up = (1.0, 2.0, 3.0), (0.5, -0.2, -1.0), (0.0, 1.0, 0.0)
    cam = dl.look_at(eye, target, up)
    np.testing.assert_allclose(np.asarray(cam.view_matrix), _lookat_reference(eye, target, up),
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(cam.point(jnp.asarray(eye))), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(cam.eye), eye, atol=1e-5)
    # The target lies straight ahead, on the view-space -z axis.
    t = np.asarray(cam.point(jnp.asarray(target)))
    assert abs(t[0]) < 1e-5 and abs(t[1]) < 1e-5 and t[2] < 0


def _world_scene():
    lights = [
        dl.PointLight(position=[[1.0, 3.0, 2.0], [-2.0, 1.0, 0.5]], ambient=0.1, diffuse=0.8,
                      specular=0.5, attenuation=(1.0, 0.1, 0.02)),
        dl.DirectionalLight(direction=(0.2, -1.0, 0.3), ambient=0.05, diffuse=0.4, specular=0.3),
        dl.SpotLight(position=(0.0, 4.0, 0.0), direction=(0.0, -1.0, -0.2), inner_angle=0.3,
                     outer_angle=0.7, falloff=2.0, ambient=0.0, diffuse=0.9, specular=0.6,
                     attenuation=(1.0, 0.0, 0.05)),
    ]
    mat = dl.Material(ka=0.2, kd=(0.6, 0.5, 0.4), ks=0.4, shininess=20.0)
    return dl.Scene(lights, mat, global_ambient=0.05,
                    fog=dl.LinearFog((0.5, 0.5, 0.6), 2.0, 15.0), specular="phong")


def _world_gbuffer():
    rng = np.random.default_rng(0)
    pos = rng.uniform(-1.5, 1.5, (6, 7, 3)) * np.array([1.0, 0.2, 1.0])
    nrm = rng.normal(size=(6, 7, 3)) * 0.3 + np.array([0.0, 1.0, 0.0])
    return dl.GBuffer(nrm, pos)


def test_shading_in_world_space_equals_shading_in_view_space():
    scene, gb = _world_scene(), _world_gbuffer()
    cam = dl.look_at((3.0, 4.0, 6.0), (0.0, 0.0, 0.0))
    world = dl.shade(scene, gb, eye=cam.eye)
    view = dl.shade(cam.transform(scene), cam.transform(gb))
    np.testing.assert_allclose(np.asarray(view), np.asarray(world), rtol=2e-4, atol=2e-5)


def test_forgetting_the_camera_matrix_changes_the_image():
    """The OpenGL pitfall: world-space lights used with a view-space G-buffer are wrong."""
    scene, gb = _world_scene(), _world_gbuffer()
    cam = dl.look_at((3.0, 4.0, 6.0), (0.0, 0.0, 0.0))
    right = dl.shade(cam.transform(scene), cam.transform(gb))
    wrong = dl.shade(scene, cam.transform(gb))
    assert float(jnp.max(jnp.abs(right - wrong))) > 1e-2


@pytest.mark.slow
def test_transform_is_differentiable_through_the_view_matrix():
    scene, gb = _world_scene(), _world_gbuffer()

    def loss(eye):
        cam = dl.look_at(eye, (0.0, 0.0, 0.0))
        return jnp.sum(dl.shade(cam.transform(scene), cam.transform(gb)))

    g = jax.grad(loss)(jnp.array([3.0, 4.0, 6.0]))
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize(
    "matrix, match",
    [
        (np.eye(3), "shape \\(4, 4\\)"),
        (np.diag([2.0, 2.0, 2.0, 1.0]), "rotation"),
        (np.vstack([np.eye(4)[:3], [0.0, 0.0, 1.0, 1.0]]), "last row"),
    ],
)
def test_camera_rejects_non_rigid_matrices(matrix, match):
    with pytest.raises(ValueError, match=match):
        dl.Camera(matrix)


def test_look_at_rejects_degenerate_input():
    with pytest.raises(ValueError, match="look_at.target"):
        dl.look_at((1.0, 1.0, 1.0), (1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="look_at.up"):
        dl.look_at((0.0, 0.0, 0.0), (0.0, 1.0, 0.0), up=(0.0, 1.0, 0.0))
    with pytest.raises(TypeError, match="Camera.transform"):
        dl.look_at((0.0, 0.0, 1.0), (0.0, 0.0, 0.0)).transform("scene")
