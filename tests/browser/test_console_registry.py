"""The console page names and colours the poses as the operator's registries
do: it keeps no copy of them, it reads them from the server's hello."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from console_run import (
    Run,
    close_console,
    launch_browser,
    needs_browser,
    open_console,
    start_run,
    stop_run_procs,
)

from operator_site.estimators import ESTIMATORS

pytestmark = [needs_browser]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Run]:
    r = start_run(tmp_path_factory.mktemp("console_registry"))
    try:
        yield r
    finally:
        r.session.close()
        stop_run_procs(r.operator, r.others)


def test_the_errors_table_shows_the_registrys_labels_and_colours(run: Run) -> None:
    pw, browser = launch_browser()
    try:
        page = open_console(browser, run.url)
        try:
            # "measured" is the page's old copy's "delayed pose": the label is the server's.
            for name in ("asekf", "measured"):
                page.wait_for_selector(f"#error-{name}")
                row = page.locator("#errors tr", has=page.locator(f"#error-{name}"))
                assert row.locator("td").nth(1).inner_text() == ESTIMATORS[name].label
                swatch = row.locator("span.sw").evaluate("e => e.style.background")
                colour = "rgb({},{},{})".format(*ESTIMATORS[name].colour)
                assert swatch.replace(" ", "") == colour
        finally:
            close_console(page)
    finally:
        browser.close()
        pw.stop()
