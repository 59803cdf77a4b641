"""The ``fleet.ray`` section: where ``navrl up --launcher ray`` places each role on a Ray cluster.

Offers:
    RayConfig: the cluster to join, the namespace of the run's supervisor actor, and the Ray
        resources each role's actor asks for (``NAME=AMOUNT`` strings: ``CPU``, ``GPU`` and
        any custom resource a node declares, which pins a role to the nodes that have it).
    RESOURCE: the pattern of one ``NAME=AMOUNT`` entry.

An empty resource list is the role's default
(:func:`rl_service.app.fleet.ray_launch.role_resources`): one CPU for each program, and
one GPU more for the inference servers and the learner when the config asks for a device
(``policy.backend: hf`` with ``policy.hf.device: cuda[:N]``). A list that is
given replaces the default whole.
"""

from __future__ import annotations

from dataclasses import dataclass

from rl_service.config.schema import Section, param

# one Ray resource request: a name (CPU, GPU or a node's custom resource) and an amount
RESOURCE = (
    r"[A-Za-z_][A-Za-z0-9_:.-]*=(\d+(\.\d*)?|\.\d+)",
    "NAME=AMOUNT entries like CPU=1, GPU=1 or navrl_sim=0.1",
)
_NAMESPACE = (r"[A-Za-z0-9_.-]{1,64}", "1-64 letters, digits, '.', '_' or '-'")
_ADDRESS = (r"\S*", "a Ray address (auto, host:port, ray://host:port) or ''")
_DEFAULT = "; [] = the role's default (1 CPU{gpu})."


@dataclass(frozen=True)
class RayConfig(Section):
    """A fleet on a Ray cluster (``fleet.launcher: ray``; extra ``[ray]``)."""

    address: str = param(  # unitless
        "", "unitless", "Ray cluster to join: '' = $RAY_ADDRESS, else the cluster running on "
        "this host (`ray start --head` first; navrl never starts one, as a cluster started "
        "by `navrl up` would end with it).", pattern=_ADDRESS,
    )  # fmt: skip
    namespace: str = param(  # unitless
        "navrl", "unitless", "Ray namespace of the run's supervisor actor (navrl-fleet-<run id>).",
        pattern=_NAMESPACE,
    )  # fmt: skip
    router: tuple[str, ...] = param(  # unitless
        (), "unitless", "Resources of the router's actor" + _DEFAULT.format(gpu=""),
        pattern=RESOURCE,
    )  # fmt: skip
    infer: tuple[str, ...] = param(  # unitless
        (), "unitless", "Resources of each inference server's actor"
        + _DEFAULT.format(gpu=", and 1 GPU when policy.hf.device is cuda"), pattern=RESOURCE,
    )  # fmt: skip
    workers: tuple[str, ...] = param(  # unitless
        (), "unitless", "Resources of each simulator worker's actor" + _DEFAULT.format(gpu=""),
        pattern=RESOURCE,
    )  # fmt: skip
    learner: tuple[str, ...] = param(  # unitless
        (), "unitless", "Resources of the learner's actor"
        + _DEFAULT.format(gpu=", and 1 GPU when policy.hf.device is cuda"), pattern=RESOURCE,
    )  # fmt: skip
    stop_timeout_s: float = param(  # s
        30.0, "s", "`navrl down` waits this long for a program to exit after SIGINT, then "
        "kills it (SIGKILL).", gt=0,
    )  # fmt: skip
