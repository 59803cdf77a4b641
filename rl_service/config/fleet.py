"""Configuration sections of the fleet: how processes connect, and which ones start where.

Offers:
    TransportConfig: the ``transport`` section (zenoh session, fleet key and envelope,
        membership timing, TLS and the router's access control), read by every process.
    FleetConfig: the ``fleet`` section (processes per role, the run folder, the inputs served
        first, what ``navrl up`` starts on this host and how supervisord treats it).
    ROLES: the roles ``navrl up`` can start (``fleet.roles``).
    STARTSECS: the default of ``fleet.startsecs``, in seconds.

The sections follow the rules of :mod:`rl_service.config` (every field a ``param`` with its
unit, doc and bounds); ``navrl config show`` lists them under ``transport.`` and ``fleet.``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from rl_service.config.fleet_ray import RayConfig
from rl_service.config.schema import OPTIONAL_PATH, ConfigError, Section, param, require, section

__all__ = ["ROLES", "STARTSECS", "FleetConfig", "TransportConfig"]

# (regex, what it means): a string field must fully match the regex; errors show the meaning.
_ENDPOINT = (r"[a-z0-9]+/\S+", "zenoh endpoints like tcp/127.0.0.1:7447")
_KEY_EXPR = (r"[^/*$#?\s]+(/[^/*$#?\s]+)*", "zenoh key chunks without wildcards, e.g. navrl")
_ENV_NAME = (r"[A-Za-z_][A-Za-z0-9_]*", "an environment variable name")
_NON_EMPTY = (r"\S.*", "a non-empty path")
_OPTIONAL_ID = (r"[^\s]{0,200}", "up to 200 characters without whitespace, or ''")
ROLES = ("router", "infer", "workers", "learner")  # what `navrl up` can start (fleet.roles)
_ROLE = ("|".join(ROLES), "router, infer, workers or learner")
_HOST = (r"([A-Za-z0-9][A-Za-z0-9_-]{0,31})?", "up to 32 letters, digits, '-' or '_', or ''")
STARTSECS = 10  # s: fleet.startsecs (measured: see rl_service/app/fleet/launch.py)


@dataclass(frozen=True)
class TransportConfig(Section):
    """Zenoh session settings shared by every process (DESIGN section 6)."""

    namespace: str = param(  # unitless
        "navrl", "unitless", "Root of every key: <ns>/alive/..., <ns>/status/...", pattern=_KEY_EXPR
    )
    mode: Literal["peer", "client", "router"] = param(  # unitless
        "peer", "unitless", "Zenoh session mode; router only for `navrl router`."
    )
    connect: tuple[str, ...] = param(  # unitless
        ("tcp/127.0.0.1:7447",),
        "unitless",
        "Endpoints to connect to (a router).",
        pattern=_ENDPOINT,
    )
    listen: tuple[str, ...] = param(  # unitless
        (), "unitless", "Endpoints to listen on; a router lists its own here.", pattern=_ENDPOINT
    )
    multicast_scouting: bool = param(  # unitless
        False, "unitless", "Multicast discovery; off so only explicit endpoints are used."
    )
    shared_key_env: str = param(  # unitless
        "NAVRL_FLEET_KEY",
        "unitless",
        "Env var with the fleet key: it seals every fleet message (weights and jobs are "
        "also signed by the learner's own key pair, learner_public_key).",
        pattern=_ENV_NAME,
    )
    authenticate: bool = param(  # unitless
        True, "unitless", "Seal every fleet message in an authenticated envelope (MAC under the "
        "fleet key over its bytes, key and run id); false only to benchmark without it: any "
        "process on the network can then forge jobs, results and status.",
    )  # fmt: skip
    run_id: str = param(  # unitless
        "", "unitless", "Run id bound into every message MAC; messages of another run id do "
        "not open, even under the same key. '' = the namespace.", pattern=_OPTIONAL_ID,
    )  # fmt: skip
    learner_public_key: str = param(  # unitless
        "", "unitless", "Hex Ed25519 public key of the learner (64 hex digits): weights and "
        "jobs must carry its signature, so the fleet key alone cannot publish them. `navrl up` "
        "on the learner's host fills it from <run_dir>/learner.pub; a host without the "
        "learner must be given that file's contents. '' = the learner's (made by `navrl up`).",
        pattern=(r"(?:[0-9a-f]{64})?", "64 lowercase hex digits, or ''"),
    )  # fmt: skip
    learner_key_file: str = param(  # unitless
        "", "unitless", "Learner only: file of its Ed25519 private key (hex, mode 0600) that "
        "signs weights and jobs; '' = <run dir>/learner.key, made on first start.",
        pattern=OPTIONAL_PATH,
    )  # fmt: skip
    replay_window_s: float = param(  # s
        120.0, "s", "A message sealed further than this from the receiver's clock is refused "
        "(clock skew plus delivery delay); within it a replay is refused by sender sequence.",
        gt=0,
    )  # fmt: skip
    announce_every_s: float = param(  # s
        1.0, "s", "Period of each process's signed announcement (membership).", gt=0
    )
    member_timeout_s: float = param(  # s
        10.0, "s", "A process whose last signed announcement is older than this, or whose "
        "liveliness token vanished, is no member (a token alone never makes one).", gt=0,
    )  # fmt: skip
    tls_root_ca: str = param(  # unitless
        "", "unitless", "PEM file of the CA that signs the routers' and clients' certificates "
        "(tls/ endpoints; deploy/README.md); '' = no TLS settings.", pattern=OPTIONAL_PATH,
    )  # fmt: skip
    tls_certificate: str = param(  # unitless
        "", "unitless", "PEM certificate this process presents on tls/ links (listen and "
        "connect).", pattern=OPTIONAL_PATH,
    )  # fmt: skip
    tls_private_key: str = param(  # unitless
        "", "unitless", "PEM private key of tls_certificate.", pattern=OPTIONAL_PATH
    )
    tls_mutual: bool = param(  # unitless
        True, "unitless", "Mutual TLS: a listener refuses a peer without a certificate of "
        "tls_root_ca, and a client presents its own.",
    )  # fmt: skip
    acl_common_names: tuple[str, ...] = param(  # unitless
        (), "unitless", "Router only: zenoh access control, default deny; the fleet's keys "
        "(<namespace>/**) only over links whose TLS certificate common name is one of these "
        "hosts (deploy/zenoh/router_acl.json5); () = off. Needs tls_mutual.",
    )  # fmt: skip

    def _check(self) -> None:
        require(self, "announce_every_s", "<", "member_timeout_s")
        if self.acl_common_names and not (self.tls_mutual and self.tls_certificate):
            raise ConfigError(
                "acl_common_names",
                "expected mutual TLS (tls_mutual true, tls_certificate set): access control "
                f"matches peers by their certificate's name, got {list(self.acl_common_names)} "
                f"with tls_mutual {self.tls_mutual} and tls_certificate "
                f"{self.tls_certificate!r}",
            )
        if bool(self.tls_certificate) != bool(self.tls_private_key):
            raise ConfigError(
                "tls_private_key",
                "expected tls_certificate and tls_private_key both set or both '', got "
                f"{self.tls_certificate!r} and {self.tls_private_key!r}",
            )


@dataclass(frozen=True)
class FleetConfig(Section):
    """How many processes of each role to launch, and where the run writes."""

    num_sim_workers: int = param(2, "count", "Simulator worker processes.", ge=1)  # count
    num_infer_servers: int = param(1, "count", "Inference server processes.", ge=1)  # count
    run_dir: str = param(  # unitless
        "runs/default", "unitless", "Run folder: checkpoints, metrics, plots.", pattern=_NON_EMPTY
    )
    router: str = param(  # unitless
        "tcp/127.0.0.1:7447", "unitless", "Endpoint this host's navrl router listens on."
    )
    sft_checkpoint: str = param(  # unitless
        "", "unitless", "SFT policy checkpoint served first and used as the KL reference."
    )
    tokenizer: str = param("", "unitless", "RVQ tokenizer file for the workers.")  # unitless
    pool: str = param("", "unitless", "Episode pool file (navrl pool).")  # unitless
    max_group_size: int = param(  # count
        16, "count", "Largest group a simulator worker runs (a job's group_size and its "
        "members; each member is a simulator kept resident): a larger job is refused.", ge=1,
    )  # fmt: skip
    roles: tuple[str, ...] = param(  # unitless
        ("router", "infer", "workers", "learner"), "unitless", "The roles `navrl up` starts on "
        "this host (a subset): router, infer (inference servers), workers, learner.",
        pattern=_ROLE,
    )  # fmt: skip
    host: str = param(  # unitless
        "", "unitless", "Short name of this host; set, every program name and process id is "
        "prefixed `<host>-` (hostb-worker0), so ids are unique across hosts. '' = none.",
        pattern=_HOST,
    )  # fmt: skip
    router_connect: tuple[str, ...] = param(  # unitless
        (), "unitless", "Endpoints of other hosts' routers this host's router connects to.",
        pattern=_ENDPOINT,
    )  # fmt: skip
    startsecs: int = param(  # s
        STARTSECS, "s", "A supervised program that exits sooner after its start failed to "
        "start (supervisord's startsecs): it must outlast the start-up (imports, loads, router "
        "wait; measured in rl_service/app/fleet/launch.py).", ge=1,
    )  # fmt: skip
    startretries: int = param(  # count
        3, "count", "Failed starts in a row after which a program is FATAL (not restarted).",
        ge=0,
    )  # fmt: skip
    ready_timeout_s: float = param(  # s
        180.0, "s", "`navrl up` waits at most this long for every program to write its start "
        "line (or go FATAL); one that has not by then fails the up, which stops the fleet.",
        gt=0,
    )  # fmt: skip
    launcher: Literal["supervisord", "ray"] = param(  # unitless
        "supervisord", "unitless", "What `navrl up` starts the programs under: supervisord on "
        "this host, or ray (actors on a Ray cluster, placed by fleet.ray; extra [ray]).",
    )  # fmt: skip
    ray: RayConfig = section(RayConfig, "Ray placement (fleet.launcher: ray).")

    def _check(self) -> None:
        if not self.roles:
            raise ConfigError("roles", f"expected at least one of {', '.join(ROLES)}, got []")
        dup = sorted({r for r in self.roles if self.roles.count(r) > 1})
        if dup:
            raise ConfigError("roles", f"expected each role once, got {dup[0]!r} twice")
