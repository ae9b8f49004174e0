"""A figure the docs quote in several places is read from its record in docs/ and must
appear, as the record gives it, everywhere it is quoted.

Each Quote names a measurement, computes its text from the JSON or CSV record that the
measuring command wrote, and lists the pages that quote it. Re-measuring (a new record)
without updating a page fails here, and so does editing one page's copy of a figure.
A page that quotes another measurement of the same thing names it as another one, with
its own figure and record, rather than under this measurement's words.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import re
from collections.abc import Callable

import pytest

from experiments import device_memory
from tests.conftest import REPO_ROOT

DOCS = REPO_ROOT / "docs"


@functools.cache
def _json(name: str) -> dict:
    return json.loads((DOCS / name).read_text())


@functools.cache
def _findings_row(sweep: str, axis: str, x: float) -> dict:
    with open(DOCS / sweep / "findings.csv", newline="") as f:
        return next(r for r in csv.DictReader(f) if r["axis"] == axis and float(r["x"]) == x)


def _mean_std(row: dict) -> str:
    return f"{float(row['psnr_mean']):.2f} ± {float(row['psnr_std']):.2f}"


def _sampler_render(sampler: str) -> str:
    run = next(r for r in _json("benchmark_samplers_cpu.json")["samplers"]["runs"]
               if r["sampler"] == sampler)  # fmt: skip
    return f"{run['render']['seconds_per_image']:.2f} s"


def _lego_l_axis() -> str:
    values = [float(_findings_row("findings_lego", "L", x)["psnr_mean"]) for x in (0, 4, 6, 8, 10)]
    return ", ".join(f"{v:.2f}" for v in values) + " dB for L = 0, 4, 6, 8, 10"


def _memory_range() -> str:
    peaks = [r["step"]["peak"] / 2**30 for r in _json("device_memory.json")["presets"]]
    return f"{min(peaks):.1f} to {max(peaks):.1f} GiB"


def _suite(part: str, words: str) -> str:
    """The test suite's record (test_suite.json) in the README's words."""
    run = _json("test_suite.json")[part]
    minutes, seconds = divmod(round(run["seconds"]), 60)
    took = f"{minutes} min {seconds} s" if minutes else f"{seconds} s"
    return words.format(took=took, **run)


@dataclasses.dataclass(frozen=True)
class Quote:
    measurement: str
    text: Callable[[], str]
    pages: tuple[str, ...]


QUOTES = (
    Quote("blender_cpu_hash on lego, seed 0, the README's picture (lego_hash_test.json)",
          lambda: f"{_json('lego_hash_test.json')['split_psnr']:.2f} dB",
          ("README.md", "docs/looking.md", "CHANGELOG.md")),
    Quote("the paper preset's train step at 1024 rays (benchmark_cpu.json)",
          lambda: f"{_json('benchmark_cpu.json')['train']['blender_paper']['seconds_per_step']:.2f} s",  # noqa: E501
          ("docs/performance.md", "CHANGELOG.md")),
    Quote("the benchmark's bare render of a lego test view, hierarchical sampler",
          lambda: _sampler_render("hierarchical"),
          ("docs/performance.md", "README.md", "CHANGELOG.md")),
    Quote("the benchmark's bare render of a lego test view, occupancy sampler",
          lambda: _sampler_render("occupancy (packed)"),
          ("docs/performance.md", "README.md", "CHANGELOG.md")),
    Quote("blender_cpu_occupancy on lego, 3 seeds (findings_lego)",
          lambda: _mean_std(_findings_row("findings_lego", "L", 10)),
          ("README.md", "docs/findings.md", "CHANGELOG.md",
           "experiments/blender_cpu_occupancy.flags")),
    Quote("the demo preset, 3 seeds (findings_demo)",
          lambda: _mean_std(_findings_row("findings_demo", "L", 10)),
          ("README.md", "docs/findings.md", "experiments/demo.flags")),
    Quote("PSNR against L on lego (findings_lego)", _lego_l_axis, ("README.md",)),
    Quote("the paper presets' device memory (device_memory.json)",
          lambda: device_memory.table(_json("device_memory.json")["presets"]),
          ("docs/performance.md",)),
    Quote("the range of the paper presets' step peaks (device_memory.json)", _memory_range,
          ("docs/training.md",)),
    Quote("the whole test suite (test_suite.json)",
          lambda: _suite("whole", "({passed} tests pass, {skipped} skipped by design) took {took}"),
          ("README.md",)),
    Quote("the tests not marked slow (test_suite.json)",
          lambda: _suite("not_slow", "took {took} ({passed} tests)"), ("README.md",)),
)  # fmt: skip


def _page(path: str) -> str:
    # A figure may be wrapped across lines in the page's prose.
    return re.sub(r"\s*\n\s*(#\s*)?", " ", (REPO_ROOT / path).read_text())


@pytest.mark.parametrize("quote", QUOTES, ids=lambda q: q.measurement)
def test_a_figure_quoted_in_several_places_is_its_records_everywhere(quote):
    text = re.sub(r"\s*\n\s*", " ", quote.text())
    missing = [page for page in quote.pages if text not in _page(page)]
    assert not missing, f"{quote.measurement}: {text!r} (from its record) is not in {missing}"


def test_the_device_memory_record_is_of_todays_presets():
    """The record's batches and samples are the presets' own, so a preset change that
    alters its memory asks for the record to be written again."""
    for record in _json("device_memory.json")["presets"]:
        config = device_memory.preset_config(record["preset"])
        assert record["batch_size"] == config.batch_size, record["preset"]
        sampler = device_memory.sampler_for(config)
        assert record["samples_per_ray"] == sampler.sizing_samples_per_ray(config)


def test_no_page_or_record_in_docs_holds_a_machines_absolute_path():
    home = re.compile(r"(/home/|/work/|/root/|/Users/|[A-Z]:\\\\)[\w.-]+")
    offenders = []
    for path in sorted(DOCS.rglob("*")):
        if path.suffix in {".md", ".json", ".csv"}:
            offenders += [f"{path.relative_to(REPO_ROOT)}: {m.group(0)}"
                          for m in home.finditer(path.read_text())]  # fmt: skip
    assert not offenders, offenders
