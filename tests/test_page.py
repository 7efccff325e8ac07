"""The upload page in a real Chromium against the running service (embedded Redis and worker)."""

import contextlib
import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Page, expect, sync_playwright

from service import keys
from tests.conftest import OUTPUT_DIR, serving, shared_model

PORT = 18877
KEYED_PORT = 18878
API_KEY = "page-test-key"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with serving(tmp_path_factory.mktemp("page-data"), PORT) as base:
        yield base


@pytest.fixture(scope="module")
def browser():
    executable = shutil.which("chromium") or "/usr/bin/chromium"
    if not Path(executable).exists():
        pytest.fail("Debian's chromium is not installed: scripts/test installs it (apt-get install chromium)")
    with sync_playwright() as playwright:
        launched = playwright.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        yield launched
        launched.close()


@contextlib.contextmanager
def opened(browser, url: str) -> Iterator[Page]:
    """The page at `url` in a fresh browser context; fails on any script error it raised."""
    context = browser.new_context(viewport={"width": 1280, "height": 800}, accept_downloads=True)
    page = context.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    yield page
    context.close()
    assert not errors, errors


@pytest.fixture
def page(browser, server) -> Iterator[Page]:
    with opened(browser, server) as page:
        yield page


def shot(page: Page, name: str) -> None:
    OUTPUT_DIR.mkdir(exist_ok=True)
    page.screenshot(path=str(OUTPUT_DIR / f"page-{name}.png"), full_page=True)


def pixels(page: Page) -> dict:
    return page.evaluate("window.heatskin.viewer.pixelStats()")


def test_upload_watch_inspect_pose_and_download(page, shared_models, validator):
    shot(page, "empty")
    page.set_input_files("#mesh-input", str(shared_model(shared_models, "CesiumMan")))
    expect(page.locator("#understood")).to_contain_text("CesiumMan.glb")
    expect(page.locator("#understood")).to_contain_text("Ready")
    expect(page.locator("input[name=resolution]")).to_have_value("128")
    page.click("#skin")
    expect(page.locator("#progress-box")).to_be_visible()
    shot(page, "progress")
    page.wait_for_function("document.body.dataset.state === 'viewing'", timeout=90_000)
    expect(page.locator("#progress-text")).to_contain_text("succeeded")
    page.wait_for_timeout(300)
    first = pixels(page)
    assert first["painted"] > 0.02 * first["total"], first
    shot(page, "viewer")

    page.locator("#bones li", has_text="leg_joint_L_2").click()
    page.wait_for_timeout(200)
    selected = pixels(page)
    assert selected["checksum"] != first["checksum"]
    expect(page.locator("#bones li[aria-selected=true]")).to_have_text("leg_joint_L_2")
    shot(page, "bone-selected")

    page.fill("#bend", "70")
    page.dispatch_event("#bend", "input")
    page.wait_for_timeout(200)
    bent = pixels(page)
    assert bent["checksum"] != selected["checksum"]
    shot(page, "bent")

    page.select_option("#view-mode", "dominant")
    page.wait_for_timeout(200)
    assert pixels(page)["checksum"] != bent["checksum"]
    shot(page, "dominant")

    page.locator("#viewer").scroll_into_view_if_needed()
    box = page.locator("#viewer").bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    expect(page.locator("#bones li[aria-selected=true]")).not_to_have_text("leg_joint_L_2")

    page.fill("#bone-search", "arm")
    assert all("arm" in t for t in page.locator("#bones li").all_inner_texts())
    expect(page.locator("#stages")).to_contain_text("diffuse")
    expect(page.locator("#report-summary")).to_contain_text("3273 vertices")
    expect(page.locator("#downloads button")).to_have_count(3)
    with page.expect_download() as download:
        page.get_by_role("button", name="Download GLB").click()
    assert download.value.suggested_filename == "CesiumMan.skinned.glb"
    validator(Path(download.value.path()).read_bytes())


def test_bad_files_show_the_reason(page, tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("hello")
    page.set_input_files("#mesh-input", str(notes))
    expect(page.locator("#error")).to_contain_text(".txt files are not supported")
    corrupt = tmp_path / "broken.glb"
    corrupt.write_bytes(b"glTF\x02\x00\x00\x00\xff\x00\x00\x00garbage")
    page.set_input_files("#mesh-input", str(corrupt))
    page.click("#skin")
    expect(page.locator("#error")).to_contain_text("truncated")
    shot(page, "error")
    mesh = tmp_path / "lonely.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    page.set_input_files("#mesh-input", str(mesh))
    expect(page.locator("#understood")).to_contain_text("Still needed: a skeleton")
    expect(page.locator("#skin")).to_be_disabled()


def test_a_reload_finds_the_running_job_again(page, shared_models):
    page.set_input_files("#mesh-input", str(shared_model(shared_models, "Soldier")))
    page.fill("input[name=resolution]", "200")
    page.click("#skin")
    expect(page.locator("#progress-text")).to_contain_text("%")
    page.reload()
    expect(page.locator("#recent li").first).to_contain_text("Soldier.glb")
    expect(page.locator("#progress-box")).to_be_visible()
    shot(page, "reloaded")
    page.wait_for_function("document.body.dataset.state === 'viewing'", timeout=120_000)
    expect(page.locator("#recent li").first).to_contain_text("succeeded")


def test_cancel_a_running_job(page, shared_models):
    page.set_input_files("#mesh-input", str(shared_model(shared_models, "Soldier")))
    page.fill("input[name=resolution]", "384")
    page.click("#skin")
    expect(page.locator("#progress-text")).to_contain_text("running", timeout=60_000)
    page.click("#cancel")
    expect(page.locator("#progress-text")).to_contain_text("canceled", timeout=30_000)
    expect(page.locator("#cancel")).to_be_hidden()


def test_phone_width_and_labelled_controls(browser, server):
    context = browser.new_context(viewport={"width": 390, "height": 844})
    page = context.new_page()
    page.goto(server)
    page.wait_for_selector("input[name=resolution]")
    assert page.evaluate("document.scrollingElement.scrollWidth") <= 390
    unlabelled = page.evaluate(
        """[...document.querySelectorAll('input, select, button, textarea')]
             .filter(e => !e.hidden && !(e.labels && e.labels.length))
             .filter(e => !e.getAttribute('aria-label') && !e.textContent.trim())
             .map(e => e.outerHTML)"""
    )
    assert unlabelled == []
    page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.id") == "drop"
    page.screenshot(path=str(OUTPUT_DIR / "page-phone.png"), full_page=True)
    context.close()


def test_a_service_that_requires_a_key_works_once_the_key_is_given(browser, shared_models, tmp_path, validator):
    env = {"HEATSKIN_REQUIRE_API_KEY": "true", "HEATSKIN_API_KEY_HASHES": json.dumps([keys.digest(API_KEY)])}
    with serving(tmp_path, KEYED_PORT, env=env) as base, opened(browser, base) as page:
        page.set_input_files("#mesh-input", str(shared_model(shared_models, "SimpleSkin")))
        page.click("#skin")
        expect(page.locator("#error")).to_contain_text("requires an X-API-Key")
        page.fill("#api-key", API_KEY)
        page.dispatch_event("#api-key", "change")
        page.click("#skin")
        page.wait_for_function("document.body.dataset.state === 'viewing'", timeout=60_000)
        with page.expect_download() as download:
            page.get_by_role("button", name="Download GLB").click()
        assert download.value.suggested_filename == "SimpleSkin.skinned.glb"
        validator(Path(download.value.path()).read_bytes())
        page.reload()
        expect(page.locator("#api-key")).to_have_value(API_KEY)
