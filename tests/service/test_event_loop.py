"""The request path stays on the event loop: no route dependency is a plain ``def``, which FastAPI would run through
the thread pool (a hand-off to another thread and back for each one, before a refusal can even be decided)."""

from __future__ import annotations

import inspect

from fastapi.dependencies.utils import get_parameterless_sub_dependant

from glfeat_service.routers import extract, health, match


def dependencies(dependant):
    for sub in dependant.dependencies:
        yield sub
        yield from dependencies(sub)


def test_every_route_dependency_is_a_coroutine_function():
    routers = (health.router, extract.router, match.router)
    routes = [route for router in routers for route in router.routes]
    assert {"/extract", "/extract/batch", "/match", "/readyz"} <= {r.path for r in routes}
    found = [(route.path, dep) for route in routes for dep in dependencies(route.dependant)]
    found += [
        (router.prefix or "/", dep)
        for router in routers
        for depends in router.dependencies
        for dep in [get_parameterless_sub_dependant(depends=depends, path="/"), *dependencies(
            get_parameterless_sub_dependant(depends=depends, path="/"))]
    ]  # fmt: skip
    assert len(found) > 10
    plain = sorted({f"{path}: {dep.call.__name__}" for path, dep in found
                    if dep.call is not None and not inspect.iscoroutinefunction(dep.call)})  # fmt: skip
    assert plain == []


def test_results_are_converted_and_encoded_in_the_worker_pool(model, monkeypatch):
    """Descriptor conversion (float16) and encoding run off the event loop, for one image and for a batch."""
    import threading

    from glfeat_contract import wire
    from glfeat_service import pipeline

    from .conftest import encode, make_image, serve

    threads = []
    to_result = pipeline.to_result

    def recording(*args, **kwargs):
        threads.append(threading.current_thread().name)
        return to_result(*args, **kwargs)

    monkeypatch.setattr(pipeline, "to_result", recording)
    body = encode(make_image(96, 64, seed=1))
    with serve(model=model) as client:
        one = client.post("/extract?descriptor_dtype=float16", content=body, headers={"content-type": "image/png"})
        batch = client.post("/extract/batch?descriptor_dtype=float16", content=wire.encode_images([body, body]),
                            headers={"content-type": wire.MSGPACK})  # fmt: skip
    assert one.status_code == batch.status_code == 200
    assert wire.decode_extract(one.content).descriptors.dtype.name == "float16"
    assert len(threads) == 3 and all(name.startswith("glfeat-worker") for name in threads), threads
