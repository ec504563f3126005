"""UDP link between the LiRA host (learning + MPC) and a quadruped robot (paper app:quad: "Its target
commands and disturbances are updated from RL implemented on a laptop PC ... every 5 times (i.e. 20 fps)
via a local ethernet").

The normative specification is docs/link_protocol.md; this package implements it with the standard library
(``socket``, ``struct``, ``zlib``, ``selectors``) and numpy only, so that the host loop stays light and the
same code can run on a small robot computer. Its modules:

* ``codec``: the wire format (docs §1-§4): message dataclasses (:class:`Hello`, :class:`Ack`, :class:`Obs`,
  :class:`Cmd`, :class:`Reset`, :class:`Estop`, :class:`Bye`), pure ``encode_*`` functions / :func:`encode`,
  and :func:`decode`, which raises only a :class:`DecodeError` subclass for any input bytes;
* ``transport``: what both ends share: the socket, the counters (docs §6), the sequence window (docs §5.3);
* ``host``: :class:`HostLink`, the host side (handshake, observations in, commands out, safe stop);
* ``robot``: :class:`RobotLink`, the robot side (what ``envs.quadruped_sim`` serves, and a template for real
  robots, docs §8).

Neither link raises on anything that arrives from the network: bad packets are dropped and counted in
``counters``. Both are single-threaded objects (call them from one thread).
"""
from lira_jax.quadruped.link import codec, host, robot
from lira_jax.quadruped.link.codec import (ACTION_LIMIT, CRC, CRC_SIZE, DEFAULT_ROBOT_PORT, FORCE_LIMIT_N, HEADER,
                                           HEADER_SIZE, MAGIC, MAX_CMD_FLOATS, MAX_DATAGRAM, MAX_OBS_DIM,
                                           MAX_PAYLOAD, OBS_FIRST, OBS_TERMINATED, PROTOCOL_VERSION, Ack,
                                           AnyMessage, BadChecksum, BadLength, BadMagic, BadPayload, BadVersion, Bye,
                                           Cmd, DecodeError, Estop, HandshakeError, Hello, IncompatibleRobot,
                                           LinkError, Message, MsgType, NonFinite, Obs, Oversized, Reason, Reset,
                                           UnknownType, decode, encode, encode_ack, encode_bye, encode_cmd,
                                           encode_estop, encode_hello, encode_obs, encode_reset, pack_frame)
from lira_jax.quadruped.link.host import HostLink, HostLinkConfig
from lira_jax.quadruped.link.robot import RobotLink, RobotLinkConfig

__all__ = [*codec.__all__, *host.__all__, *robot.__all__]
