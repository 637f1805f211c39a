"""End to end in a real browser: ``hil up --dash`` (lockstep, a long run) and headless
Chromium driven by selenium read the gains from the page, change Kp of joint 2, see the
change in the controller (asked directly on its admin port, not through the page) and on
the page, press the e-stop and see SAFE_STOP, save a screenshot, reset and start again; the
final report lists the page's gain change as it lists a ``hil tune``.

Skipped, with the reason, where no browser is installed: ``apt-get install chromium
chromium-driver`` (docs/dash.md; .ci/run does it); selenium comes with the test extra.
"""

from __future__ import annotations

import json
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time

import pytest

from hil.admin_client import request
from hil_tests.programs import REPO

CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

try:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait
except ImportError:  # pragma: no cover - depends on the machine
    webdriver = None

pytestmark = [
    pytest.mark.skipif(webdriver is None, reason="selenium is not installed: pip install -e "
                       "'.[test]' (docs/dash.md)"),
    pytest.mark.skipif(CHROMIUM is None or not shutil.which(CHROMEDRIVER),
                       reason="no headless browser: apt-get install chromium chromium-driver "
                       "(docs/dash.md)"),
    pytest.mark.timeout(300),
]

WAIT_S = 90.0     # the machine may be loaded: lockstep runs slower, never wrong


def _lines(stream, out: queue.Queue) -> None:
    for line in stream:
        out.put(line)


@pytest.fixture
def session(tmp_path, free_port):
    """``hil up --dash 0`` in lockstep; yields (page URL, admin address, process)."""
    p = subprocess.Popen([sys.executable, "-m", "hil", "up", "--mode", "lockstep", "--port", "0",
                          "--admin-port", str(free_port), "--duration", "3000", "--dash", "0",
                          # a long hold after the first move: RUNNING for 3000 s simulated,
                          # however fast lockstep runs on this machine
                          "--set", "scenario.hold_s=3000",
                          "--json", "--workdir", str(tmp_path)], cwd=REPO,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err: queue.Queue = queue.Queue()
    threading.Thread(target=_lines, args=(p.stderr, err), daemon=True).start()
    url, seen = None, []
    deadline = time.monotonic() + WAIT_S
    while url is None and time.monotonic() < deadline and p.poll() is None:
        try:
            line = err.get(timeout=0.5)
        except queue.Empty:
            continue
        seen.append(line)
        m = re.search(r"hil up: dash: (http://127\.0\.0\.1:\d+/) ", line)
        url = m.group(1) if m else None
    if url is None:
        p.kill()
        pytest.fail("hil up --dash printed no page address: " + "".join(seen)[-2000:])
    try:
        yield url, ("127.0.0.1", free_port), p
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            p.communicate(timeout=60)


@pytest.fixture
def browser():
    opts = webdriver.ChromeOptions()
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
              "--window-size=1600,1000"):
        opts.add_argument(a)
    if CHROMIUM:
        opts.binary_location = CHROMIUM
    d = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    d.set_page_load_timeout(WAIT_S)
    yield d
    d.quit()


def test_tune_joint_2_and_estop_from_the_page(session, browser, tmp_path):
    url, admin, proc = session
    wait = WebDriverWait(browser, WAIT_S, poll_frequency=0.1)
    browser.get(url)
    text = lambda el_id: browser.find_element(By.ID, el_id).text  # noqa: E731
    wait.until(lambda d: text("state") == "RUNNING")

    # the page shows the controller's gains (the oracle: the admin port itself)
    kp = request(admin, {"cmd": "status"})["gains"]["kp"]
    field = browser.find_element(By.ID, "kp-2")
    wait.until(lambda d: field.get_attribute("value") != "")
    assert float(field.get_attribute("value")) == kp[1] == 150.0
    shown = [float(browser.find_element(By.ID, f"kp-{j}").get_attribute("value")) for j in (1, 3, 6)]
    assert shown == [kp[0], kp[2], kp[5]]

    # change Kp of joint 2: the controller has it, the page reads it back
    # as a person does: click in the field, select its text, type over it, Enter (one focus:
    # the page refreshes only fields that are neither focused nor edited)
    field.click()
    field.send_keys(Keys.CONTROL + "a" + Keys.NULL + "120" + Keys.ENTER)
    try:
        wait.until(lambda d: request(admin, {"cmd": "status"})["gains"]["kp"][1] == 120.0)
    except Exception:  # say what the page showed
        raise AssertionError(f"kp of joint 2 not changed; the page says {text('reply')!r}, "
                             f"{text('banner')!r}; field {field.get_attribute('value')!r}") from None
    wait.until(lambda d: "120" in text("reply") and "kp" in text("reply"))
    wait.until(lambda d: "dirty" not in field.get_attribute("class")
               and field.get_attribute("value") == "120")
    wait.until(lambda d: "gain changes\n1" in text("timing") or "gain changes 1" in text("timing"))
    # the plots are fed: samples of the controller's trace arrived and moved on
    n0 = browser.execute_script("return data.t.length")
    wait.until(lambda d: d.execute_script("return data.t.length") > n0 > 0)
    assert browser.execute_script("return marks.length") == 1   # the gain change is marked

    # the e-stop button: ESTOP, then SAFE_STOP with its cause
    browser.find_element(By.ID, "btn-estop").click()
    wait.until(lambda d: text("state") == "SAFE_STOP")
    assert "SAFE_STOP" in text("cause")
    assert request(admin, {"cmd": "status"})["state"] == "SAFE_STOP"

    shot = tmp_path / "dash.png"
    assert browser.save_screenshot(str(shot))
    png = shot.read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    import matplotlib.image as mpimg
    img = mpimg.imread(str(shot))
    assert img.shape[0] >= 800 and img.shape[1] >= 1400 and img[..., :3].std() > 0.05  # not blank

    # and back: Reset passes INIT_CHECK to READY, Start runs the trajectory again
    browser.find_element(By.ID, "btn-reset").click()
    wait.until(lambda d: text("state") == "READY")
    browser.find_element(By.ID, "btn-start").click()
    wait.until(lambda d: text("state") == "RUNNING")

    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    rep = json.loads(out)
    changes = rep["gain_changes"]
    assert len(changes) == 1 and changes[0]["applied"]["kp"]["new"][1] == 120.0
    assert changes[0]["request"] == {"kp": [[1, 120.0]]} and "cause" not in changes[0]
