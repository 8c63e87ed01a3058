"""The self-contained Meshcat HTML opens in headless Chromium, and the robot is in the picture.

Chromium is Debian's `chromium-headless-shell` (`make setup` installs it). The screenshot of
the recording is compared with one of the same page with the robot's geometry deleted: the
robot must account for a visible share of the pixels.
"""

import os
import shutil
import signal
import subprocess
import time

import numpy as np
from PIL import Image
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator

from n2m_drake.scenario import load_scenario
from n2m_drake.station import ARM_INSTANCE, BASE_INSTANCE, build_station

CHROMIUM = "chromium-headless-shell"


def screenshot(html_path, png_path, attempts=3, wait_s=60.0):
    """Chromium's screenshot of the page. Headless Chromium with `--virtual-time-budget`
    sometimes writes the PNG and then never exits, or hangs before it (a known, intermittent
    issue; CI saw one run past 120 s): each attempt gets `wait_s` of wall time, is killed once
    the PNG is complete or its time is up, and a failed attempt is retried."""
    command = [
        shutil.which(CHROMIUM) or CHROMIUM, "--no-sandbox", "--disable-gpu",
        "--disable-dev-shm-usage", "--enable-unsafe-swiftshader", "--window-size=480,360",
        "--virtual-time-budget=8000", f"--screenshot={png_path}", f"file://{html_path}",
    ]  # fmt: skip
    errors = []
    for _ in range(attempts):
        png_path.unlink(missing_ok=True)
        process = subprocess.Popen(
            command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
        )
        deadline = time.monotonic() + wait_s
        while process.poll() is None and time.monotonic() < deadline and not _complete(png_path):
            time.sleep(0.2)
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
        _, stderr = process.communicate()
        if _complete(png_path):
            return np.asarray(Image.open(png_path).convert("RGB"), dtype=np.int16)
        errors.append(f"exit {process.returncode}: {stderr.decode(errors='replace')[-500:]}")
    raise AssertionError(f"{CHROMIUM} wrote no screenshot in {attempts} attempts: {errors}")


def _complete(png_path):
    """The PNG is there and decodes (Chromium writes it in one go, but may be mid-write)."""
    try:
        with Image.open(png_path) as image:
            image.load()
        return True
    except (OSError, SyntaxError):
        return False


def test_meshcat_html_shows_the_robot_in_headless_chromium(tmp_path):
    assert shutil.which(CHROMIUM), f"{CHROMIUM} missing: `make setup` installs it"
    scenario = load_scenario(filename="diagrams/pick.yaml", data="{head_camera: {fps: 0}}")
    meshcat = Meshcat()
    station = build_station(scenario, meshcat=meshcat)
    simulator = Simulator(station.diagram)
    station.visualizer.StartRecording(False)
    simulator.AdvanceTo(0.05)
    station.visualizer.StopRecording()
    station.visualizer.PublishRecording()
    meshcat.SetCameraPose([-2.0, -2.0, 2.0], [0.0, 0.0, 0.6])
    with_robot = tmp_path / "robot.html"
    with_robot.write_text(meshcat.StaticHtml())
    for instance in (BASE_INSTANCE, ARM_INSTANCE):
        meshcat.Delete(f"visualizer/{instance}")
    without_robot = tmp_path / "no_robot.html"
    without_robot.write_text(meshcat.StaticHtml())
    image = screenshot(with_robot, tmp_path / "robot.png")
    empty = screenshot(without_robot, tmp_path / "no_robot.png")
    assert image.shape == (360, 480, 3)
    changed = np.abs(image - empty).max(axis=2) > 30
    # The base and the arm cover a few percent of the view (~3 % here); the rest is the same.
    assert 0.01 < changed.mean() < 0.3
    rows, cols = np.nonzero(changed)
    assert rows.min() > 60 and cols.max() - cols.min() > 30  # a solid blob below the controls
