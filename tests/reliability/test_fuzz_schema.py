"""Fuzzing: the decoder with mutated image bytes (fast), and the whole HTTP API from its
OpenAPI schema with schemathesis (slow, bounded).

The decoder may accept a damaged file (JPEG decoders tolerate damaged entropy data) or refuse
it, but only ever with one of our domain errors (415/413), never with another exception that
the API would turn into a 500.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given
from hypothesis import settings as hsettings
from hypothesis import strategies as st
from PIL import Image

from tests.support.images import encode, image_in_mode, textured_rgb

try:
    # schemathesis imports its OpenAPI machinery lazily, and pytest rewrites (re-parses) those
    # modules on import. Parsing them deep inside a running test trips a CPython 3.11 bug
    # ("AST constructor recursion depth mismatch"); importing them here, at collection time
    # with a shallow stack, does not.
    import schemathesis.specs.openapi.schemas  # noqa: F401
except ImportError:  # the test below skips with a reason
    pass

_RGB = Image.fromarray(textured_rgb(96, 48, seed=3))
SEEDS = {
    "jpeg": encode(_RGB, "JPEG", quality=85),
    "png": encode(_RGB, "PNG"),
    "webp": encode(_RGB, "WEBP", quality=80),
    "png16": image_in_mode("RGB16", 96, 48)[0],
    "cmyk": image_in_mode("CMYK", 96, 48)[0],
}


@st.composite
def mutated_images(draw) -> bytes:
    data = bytearray(SEEDS[draw(st.sampled_from(sorted(SEEDS)))])
    kind = draw(st.sampled_from(["flip", "truncate", "splice", "header"]))
    if kind == "flip":
        for _ in range(draw(st.integers(1, 8))):
            pos = draw(st.integers(0, len(data) - 1))
            data[pos] = draw(st.integers(0, 255))
    elif kind == "truncate":
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif kind == "splice":
        pos = draw(st.integers(0, len(data)))
        data[pos:pos] = draw(st.binary(min_size=1, max_size=64))
    else:  # damage the first 64 bytes, where the size and format live
        pos = draw(st.integers(0, min(63, len(data) - 1)))
        data[pos] = draw(st.integers(0, 255))
    return bytes(data)


@hsettings(max_examples=300, deadline=None, derandomize=True,
           suppress_health_check=[HealthCheck.too_slow])
@given(data=mutated_images())
def test_decoder_refuses_damaged_images_only_with_domain_errors(data: bytes) -> None:
    from app.exceptions import PayloadTooLargeError, UnsupportedMediaError
    from app.vision.imageio import decode_image, probe_image

    max_pixels = 1_000_000
    try:
        info = probe_image(data)
    except (UnsupportedMediaError, PayloadTooLargeError) as exc:
        assert exc.message
        return
    try:
        decoded = decode_image(data, max_pixels=max_pixels)
    except (UnsupportedMediaError, PayloadTooLargeError) as exc:
        assert exc.message
        return
    assert decoded.rgb.dtype == np.uint8 and decoded.rgb.ndim == 3 and decoded.rgb.shape[2] == 3
    assert decoded.width * decoded.height <= max_pixels
    assert {decoded.width, decoded.height} == {info.width, info.height}


@hsettings(max_examples=100, deadline=None, derandomize=True)
@given(data=st.binary(min_size=0, max_size=512))
def test_decoder_refuses_random_bytes(data: bytes) -> None:
    """Bytes that are no image are refused, with a domain error and a message; one that
    decodes, or another exception, fails the test."""
    from app.exceptions import PayloadTooLargeError, UnsupportedMediaError
    from app.vision.imageio import decode_image

    with pytest.raises((UnsupportedMediaError, PayloadTooLargeError)) as refused:
        decode_image(data, max_pixels=1_000_000)
    assert refused.value.message


# --- schemathesis: the whole API from its OpenAPI schema ----------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_openapi_schema_fuzz_no_server_errors_and_conforming_responses(settings) -> None:
    """Every operation of the OpenAPI schema, fuzzed (bounded), against the app in-process:
    no 5xx, status codes, content types and bodies as documented."""
    schemathesis = pytest.importorskip("schemathesis")
    from schemathesis.checks import (
        content_type_conformance,
        not_a_server_error,
        response_schema_conformance,
        status_code_conformance,
    )

    from tests.support import open_client, run_worker_until_idle
    from tests.support.images import pano_jpeg

    with open_client(settings) as client:
        # Something to find: two ready panoramas, so /query, /view and GET by id have data.
        for seed in (1, 2):
            response = client.post(
                "/panoramas",
                files={"image": (f"p{seed}.jpg", pano_jpeg(seed), "image/jpeg")},
                data={"lat": str(47.0 + seed * 1e-3), "lon": "8.0"},
            )
            assert response.status_code in (200, 202), response.text
        run_worker_until_idle(settings)

        app = client.app

        async def without_lifespan(scope, receive, send):
            """The app, already started by ``client``: schemathesis' own test client must not
            run the lifespan again (its shutdown would unload the model and index)."""
            if scope["type"] == "lifespan":
                while True:
                    message = await receive()
                    if message["type"] == "lifespan.startup":
                        await send({"type": "lifespan.startup.complete"})
                    elif message["type"] == "lifespan.shutdown":
                        await send({"type": "lifespan.shutdown.complete"})
                        return
            await app(scope, receive, send)

        schema = schemathesis.openapi.from_asgi("/openapi.json", without_lifespan)
        checks = [not_a_server_error, status_code_conformance, content_type_conformance,
                  response_schema_conformance]
        failures: list[str] = []
        n_cases = 0
        def fuzz(operation) -> None:
            label = f"{operation.method.upper()} {operation.path}"

            @hsettings(max_examples=25, deadline=None, derandomize=True,
                       suppress_health_check=list(HealthCheck))
            @given(case=operation.as_strategy())
            def run(case) -> None:
                nonlocal n_cases
                n_cases += 1
                try:
                    # An unhandled exception in the app propagates out of call(): a 500.
                    response = case.call()
                    case.validate_response(response, checks=checks)
                except Exception as exc:  # noqa: BLE001 - collected, reported together below
                    failures.append(f"{label}: {type(exc).__name__}: {str(exc)[:600]}")
                    raise

            try:
                run()
            except Exception as exc:  # noqa: BLE001 - recorded above, or recorded here
                if not any(f.startswith(label + ":") for f in failures):
                    failures.append(f"{label}: could not run: {type(exc).__name__}: {exc}")

        for result in schema.get_all_operations():
            fuzz(result.ok())
        assert client.get("/readyz").status_code == 200, "the fuzzing unloaded the app"
        print(f"schemathesis: {n_cases} generated requests over the API's operations")
        assert not failures, "\n\n".join(failures[:10])
        assert n_cases > 0
