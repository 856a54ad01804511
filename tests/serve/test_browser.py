"""The studio in headless Debian Chromium (selenium): upload, run, play, pixels move, errors show."""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import requests

from tests.serve.helpers import ARTIFACTS

pytestmark = pytest.mark.slow

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
DRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
FLAGS = ("--headless --no-sandbox --disable-gpu --disable-quic --no-first-run --disable-background-networking "
         "--disable-component-update --disable-sync --enable-unsafe-swiftshader "
         "--autoplay-policy=no-user-gesture-required --use-fake-ui-for-media-stream "
         "--use-fake-device-for-media-stream --window-size=1200,860").split()


@pytest.fixture(scope="module")
def browser():
    webdriver = pytest.importorskip("selenium.webdriver")
    if not (Path(CHROMIUM).exists() and Path(DRIVER).exists()):
        pytest.skip("needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in FLAGS:
        options.add_argument(flag)
    profile = tempfile.mkdtemp(prefix="scantalk-chromium-")
    options.add_argument(f"--user-data-dir={profile}")
    driver = webdriver.Chrome(service=Service(DRIVER), options=options)
    driver.set_script_timeout(30)
    yield driver
    driver.quit()
    shutil.rmtree(profile, ignore_errors=True)


def _until(predicate, timeout: float, what: str):
    end = time.time() + timeout
    while time.time() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.25)
    raise AssertionError(f"timed out waiting for {what}")


def _mouth_times(npz_bytes: bytes, tmp: Path) -> tuple[float, float]:
    """The times (s) of the least and the most open mouth, from the downloaded result."""
    path = tmp / "result.npz"
    path.write_bytes(npz_bytes)
    with np.load(path, allow_pickle=False) as data:
        verts, fps = data["vertices"], float(data["fps"])
    disp = np.linalg.norm(verts - verts[0], axis=2)
    moving = np.argsort(disp.max(axis=0))[-max(8, verts.shape[1] // 50):]
    amount = disp[:, moving].mean(axis=1)
    return (int(np.argmin(amount[1:])) + 1.5) / fps, (int(np.argmax(amount)) + 0.5) / fps


def test_studio_upload_run_play_and_errors(browser, real_server, inputs, speech_wav, tmp_path):
    from selenium.webdriver.common.by import By

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    srv = real_server
    browser.get(f"{srv.url}/?token=t0ken")  # the page gets the token cookie for its own requests
    _until(lambda: browser.execute_script("return !!(window.studio && window.studio.viewer)"), 30, "the studio")

    browser.find_element(By.ID, "mesh-input").send_keys(str(inputs["head"]))
    report = _until(lambda: "vertices" in browser.find_element(By.ID, "report").text
                    and browser.find_element(By.ID, "report").text, 60, "the inspect report")
    assert "5020 vertices" in report and "mouth opening: likely" in report
    browser.save_screenshot(str(ARTIFACTS / "studio_input.png"))
    browser.find_element(By.ID, "audio-input").send_keys(str(speech_wav))
    browser.find_element(By.ID, "run").click()
    phase = _until(lambda: browser.execute_script(
        "const p = window.studio.state.phase; return (p === 'done' || p === 'failed') && p"), 300, "the job")
    assert phase == "done", browser.find_element(By.ID, "error").text
    job = browser.execute_script("return window.studio.state.job")
    assert browser.execute_script("return window.studio.state.duration") > 1.0

    t_closed, t_open = _mouth_times(srv.get(f"/api/jobs/{job['id']}/result.npz").content, tmp_path)
    box = browser.execute_script("return window.studio.mouthBox()")
    assert box and box[2] - box[0] > 10 and box[3] - box[1] > 5, box
    shots = {}
    for name, t in (("closed", t_closed), ("open", t_open)):
        browser.execute_script("window.studio.seek(arguments[0])", t)
        time.sleep(0.5)
        shots[name] = np.array(browser.execute_script("return window.studio.pixels(arguments[0])", box),
                               dtype=np.float64)
        browser.save_screenshot(str(ARTIFACTS / f"studio_mouth_{name}.png"))
    diff = np.abs(shots["open"] - shots["closed"]).reshape(-1, 4)[:, :3]
    changed = float((diff.max(axis=1) > 8).mean())
    assert changed > 0.02, f"mouth region pixels barely change between {t_closed:.2f} s and {t_open:.2f} s"

    browser.find_element(By.ID, "view-side").click()
    time.sleep(0.3)
    browser.find_element(By.ID, "view-front").click()
    browser.execute_script("window.studio.seek(0)")
    browser.find_element(By.ID, "play").click()
    time.sleep(0.6)
    playing = browser.execute_script(
        "const a = document.getElementById('audio'); return [a.paused, a.currentTime, a.duration]")
    assert playing[0] is False and 0.1 < playing[1] < playing[2], playing
    scrub = float(browser.find_element(By.ID, "scrub").get_attribute("value"))
    assert scrub > 0.0  # the animation follows the audio clock
    browser.save_screenshot(str(ARTIFACTS / "studio_playing.png"))
    links = {a.get_attribute("data-format"): a.get_attribute("href")
             for a in browser.find_elements(By.CSS_SELECTOR, "#downloads a")}
    assert set(links) == {"npz", "glb", "usd", "pc2", "mp4"} and all(job["id"] in h for h in links.values())

    # The microphone (Chromium's fake device): MediaRecorder -> WAV encoded in the page -> the upload.
    browser.find_element(By.ID, "record").click()
    _until(lambda: "recording" in browser.find_element(By.ID, "record-state").text, 10, "recording")
    time.sleep(1.5)
    browser.find_element(By.ID, "record").click()
    _until(lambda: browser.find_element(By.ID, "audio-name").text == "recording.wav", 15, "the recording")
    size = browser.execute_script("return window.studio.state.audio.size")
    assert size > 44 + 16000, size  # a WAV header and more than 0.5 s of 16-bit samples

    bad = tmp_path / "broken.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nf 1 2 7\n")
    api = requests.post(srv.url + "/api/inspect", files={"mesh": ("broken.obj", bad.read_bytes())},
                        headers=srv.headers, timeout=30).json()["error"]
    browser.find_element(By.ID, "mesh-input").send_keys(str(bad))
    shown = _until(lambda: browser.find_element(By.ID, "error").is_displayed()
                   and browser.find_element(By.ID, "error").text, 30, "the error message")
    assert shown == api and shown.startswith("broken.obj: ")
    browser.save_screenshot(str(ARTIFACTS / "studio_error.png"))
