"""A YCB object's model.urdf is read defensively: the files it names stay inside the object's folder,
and a broken URDF or texture is a one-line error naming the file."""

from __future__ import annotations

import shutil

import pytest

from scenarios.ycb import read_model, read_texture
from shared.base.errors import UserError


@pytest.fixture
def banana(tmp_path, ycb_root):
    folder = tmp_path / "YcbBanana"
    shutil.copytree(ycb_root / "YcbBanana", folder)
    return folder


def test_the_test_object_reads(banana):
    model = read_model(banana)
    assert model.mass > 0 and model.collision_mesh.is_file() and model.collision_mesh.parent == banana.resolve()


@pytest.mark.parametrize("name", ["../../../etc/passwd", "/etc/passwd", "sub/../../YcbPear/collision_vhacd.obj"])
def test_a_mesh_path_outside_the_objects_folder_is_refused(banana, name):
    urdf = banana / "model.urdf"
    text = urdf.read_text()
    start = text.index('filename="') + len('filename="')
    urdf.write_text(text[:start] + name + text[text.index('"', start) :])
    with pytest.raises(UserError, match="names a file outside its folder"):
        read_model(banana)


@pytest.mark.parametrize(
    "text, words",
    [
        ("<robot><link", "cannot read"),
        ("<robot><link name='x'/></robot>", "not a usable YCB object URDF"),
        (None, "not a usable YCB object URDF"),  # a mass that is not a number
    ],
)
def test_a_broken_urdf_is_one_line(banana, text, words):
    urdf = banana / "model.urdf"
    if text is None:
        good = urdf.read_text()
        start = good.index('<mass value="') + len('<mass value="')
        text = good[:start] + "heavy" + good[good.index('"', start) :]
    urdf.write_text(text)
    with pytest.raises(UserError) as err:
        read_model(banana)
    assert words in str(err.value) and str(urdf) in str(err.value) and "\n" not in str(err.value)


def test_a_broken_texture_is_one_line(tmp_path):
    bad = tmp_path / "texture_map.png"
    bad.write_bytes(b"\x89PNG not really")
    with pytest.raises(UserError, match="texture_map.png cannot be read as an image"):
        read_texture(bad)
