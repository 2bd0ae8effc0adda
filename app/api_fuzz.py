"""Property-based fuzzing of a live server's API against its own OpenAPI (schemathesis).

Every operation of ``/openapi.json`` gets ``max_examples`` generated requests (valid ones and,
with ``negative``, invalid ones) with the operator token; each response is checked:

- ``fuzz_server_errors``: responses with a 5xx status (a bug, or an undeclared failure);
- ``fuzz_schema_violations``: a status, content type, header or body the schema does not
  declare, or a request the schema forbids answered with success.

Fixed ``seed`` and no example database, so two runs send the same requests. Operations that
would never return (the event stream) or would start long work the fuzzer cannot wait for
are listed in ``SKIPPED`` and counted in ``operations_skipped``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

SKIPPED = {
    ("GET", "/api/stream/events"): "an endless event stream",
    ("POST", "/api/studies"): "starts a multi-minute study process",
    ("POST", "/api/analysis/pose-recovery/{policy_id}"): "runs the simulated cell for every pose (minutes)",
}
"""Operations the fuzzer leaves out, with the reason."""

MAX_FAILURE_SAMPLES = 20


@dataclass
class FuzzReport:
    """Counts and the first few failures (operation, check, status, message)."""

    operations: int = 0
    operations_skipped: int = 0
    requests: int = 0
    server_errors: int = 0
    schema_violations: int = 0
    samples: list[dict] = field(default_factory=list)

    def note(self, label: str, kind: str, status: int, message: str) -> None:
        if kind == "server_error":
            self.server_errors += 1
        else:
            self.schema_violations += 1
        if len(self.samples) < MAX_FAILURE_SAMPLES:
            self.samples.append({"operation": label, "check": kind, "status": status, "message": message[:500]})

    def as_dict(self, wall_s: float) -> dict:
        return {
            "fuzz_server_errors": self.server_errors,
            "fuzz_schema_violations": self.schema_violations,
            "fuzz_operations": self.operations,
            "fuzz_operations_skipped": self.operations_skipped,
            "fuzz_requests": self.requests,
            "fuzz_wall_s": round(wall_s, 1),
            "fuzz_failures": self.samples,
        }


def _checks():
    """Server errors, and everything that makes a reply differ from the schema (or accept what it forbids)."""
    from schemathesis.checks import not_a_server_error
    from schemathesis.specs.openapi.checks import (
        content_type_conformance,
        negative_data_rejection,
        response_headers_conformance,
        response_schema_conformance,
        status_code_conformance,
    )

    return [
        not_a_server_error,
        status_code_conformance,
        content_type_conformance,
        response_headers_conformance,
        response_schema_conformance,
        negative_data_rejection,
    ]


def _failure_kind(failure) -> str:
    from schemathesis.core.failures import ServerError

    return "server_error" if isinstance(failure, ServerError) else type(failure).__name__


def _record(report: FuzzReport, label: str, response, exc: BaseException, case) -> None:
    from schemathesis.core.failures import Failure, FailureGroup

    failures = list(exc.exceptions) if isinstance(exc, FailureGroup) else [exc]
    request = f" (request: {case.as_curl_command()[:200]}; reply: {response.text[:120]!r})"
    for failure in failures:
        title = failure.title if isinstance(failure, Failure) else type(failure).__name__
        kind = _failure_kind(failure) if isinstance(failure, Failure) else type(failure).__name__
        report.note(label, kind, response.status_code, f"{title}{request}")


def _fuzz_operation(
    operation, report: FuzzReport, base_url: str, headers: dict, seed: int, max_examples: int, negative: bool
) -> None:
    """Generate and send ``max_examples`` cases per generation mode for one operation."""
    import hypothesis
    from hypothesis import HealthCheck, Phase, given
    from schemathesis import GenerationMode

    checks = _checks()
    label = f"{operation.method.upper()} {operation.path}"
    modes = [GenerationMode.POSITIVE] + ([GenerationMode.NEGATIVE] if negative else [])
    for mode in modes:
        strategy = operation.as_strategy(generation_mode=mode)

        @hypothesis.settings(
            max_examples=max_examples,
            database=None,
            deadline=None,
            derandomize=False,
            phases=[Phase.explicit, Phase.generate],
            suppress_health_check=list(HealthCheck),
            report_multiple_bugs=True,
            print_blob=False,
        )
        @hypothesis.seed(seed)
        @given(case=strategy)
        def run(case) -> None:
            response = case.call(base_url=base_url, headers=headers, timeout=30)
            report.requests += 1
            try:
                case.validate_response(response, checks=checks)
            except BaseException as exc:  # a check failed: counted, then the next example
                _record(report, label, response, exc, case)

        try:
            run()
        except hypothesis.errors.Unsatisfiable:
            if mode == GenerationMode.POSITIVE:
                report.note(label, "generation:Unsatisfiable", 0, "no valid request can be generated")
            # else: nothing about the operation can be made invalid (no parameters, no body)
        except Exception as exc:  # noqa: BLE001 - generation itself failed for this operation
            report.note(label, f"generation:{type(exc).__name__}", 0, str(exc))


def fuzz_live_server(base_url: str, token: str, seed: int = 0, max_examples: int = 10, negative: bool = True) -> dict:
    """Fuzz every operation of the server at ``base_url`` (e.g. ``http://127.0.0.1:8000``) with ``token``.

    Returns ``fuzz_server_errors``, ``fuzz_schema_violations``, ``fuzz_operations``,
    ``fuzz_operations_skipped``, ``fuzz_requests``, ``fuzz_wall_s`` and up to 20 ``fuzz_failures``.
    """
    import schemathesis

    started = time.monotonic()
    base_url = base_url.rstrip("/")
    schema = schemathesis.openapi.from_url(f"{base_url}/openapi.json")
    report = FuzzReport()
    headers = {"Authorization": f"Bearer {token}"}
    for result in schema.get_all_operations():
        operation = result.ok()
        if (operation.method.upper(), operation.path) in SKIPPED:
            report.operations_skipped += 1
            continue
        report.operations += 1
        _fuzz_operation(operation, report, base_url, headers, seed, max_examples, negative)
    return report.as_dict(time.monotonic() - started)
