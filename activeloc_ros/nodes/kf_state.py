"""
The kf node's state file and its per-target book: nothing fused is lost to a ``kill -9``.

With parameter ``state_file`` set, the kf writes (atomically, :mod:`activeloc_ros.persistence`,
kind ``kf``) after every measurement or miss message it processed (fused, negative or
rejected), before it publishes what it did: every target's belief (sample set with its random
stream, or filter), the counters, the stamp of its last event and of its last published
estimate, the stamps of every message it processed, and its last ``kf`` status. On start it
restores them and publishes the restored clouds, estimates (with the stamps they had) and
last statuses (latched on ``kf/status``).

Messages are matched to what was processed by their key (:func:`message_key`: the stamp and
every number of the message): a measurement or miss the kf has processed before is skipped
without a status. So the measurement and miss topics can be transient local: a kf that
restarts receives again what the sensor sent while it was down (and what it processed but
had not saved yet), and fuses each exactly once. (A message with a zero stamp has no key: it
is refused each time it comes.)

A picture (``stereo/detections``, :mod:`activeloc_ros.nodes.kf_pictures`) updates several
targets at once: its key goes into the book of every target it updated, a picture whose key
is in any book is skipped, and the file is written once for the whole picture, after every
target's update and before any of its statuses. So a restart finds a picture either in
every book it updated or in none (nothing of it fused, it is processed again). A picture
that updated no target leaves no key: processed again, it changes nothing.
"""

from dataclasses import dataclass, field
import hashlib
import struct
from typing import Dict, List, Optional, Tuple

from activeloc_ros.persistence import (
    KF_KIND, kf_payload, read_state, restore_kf, StateError, StateReader, to_json,
    write_state,
)
import numpy as np

COUNTERS = ('fused', 'rejected', 'last_stamp', 'published_stamp')


@dataclass
class TargetBook:
    """What the kf node keeps of one target beside its belief."""

    fused: int = 0
    rejected: int = 0
    last_reason: str = ''
    last_stamp: int = -1  # ns of the last event (fused or negative); -1: none
    published_stamp: int = -1  # ns of the last estimate published; -1: none yet
    seen: set = field(default_factory=set)  # message_key of every message processed
    last_status: Optional[Tuple[int, str, List[Tuple[str, str]]]] = None  # level, message, values


def message_key(msg) -> Optional[int]:
    """
    Return the key (a signed 64-bit int) of a measurement, miss or picture; None: zero stamp.

    The blake2b digest of the frame, the stamp and every number the kf reads: two messages
    with the same key are the same picture's. A picture (sensor_msgs/PointCloud2 of
    ``stereo/detections``) is keyed by its frame, stamp, layout (fields, sizes, byte order)
    and data bytes.
    """
    stamp = msg.header.stamp
    if stamp.sec == 0 and stamp.nanosec == 0:
        return None
    digest = hashlib.blake2b(digest_size=8)
    digest.update(msg.header.frame_id.encode('utf-8', 'replace'))
    digest.update(struct.pack('<iI', stamp.sec, stamp.nanosec))
    if hasattr(msg, 'fields'):  # a picture: its layout, then its bytes as they are
        for f in msg.fields:
            digest.update(f.name.encode('utf-8', 'replace') + b'\0')
            digest.update(struct.pack('<IBI', f.offset, f.datatype, f.count))
        digest.update(struct.pack('<IIIIB?', msg.height, msg.width, msg.point_step,
                                  msg.row_step, msg.is_bigendian, msg.is_dense))
        digest.update(bytes(msg.data))
        return int.from_bytes(digest.digest(), 'little', signed=True)
    pose = msg.pose.pose if hasattr(msg.pose, 'covariance') else msg.pose
    numbers = [pose.position.x, pose.position.y, pose.position.z, pose.orientation.x,
               pose.orientation.y, pose.orientation.z, pose.orientation.w]
    if hasattr(msg.pose, 'covariance'):
        numbers += list(msg.pose.covariance)
    digest.update(struct.pack(f'<{len(numbers)}d', *numbers))
    return int.from_bytes(digest.digest(), 'little', signed=True)


def save(path: str, mission_sha256: str, beliefs, books: Dict[str, TargetBook]) -> None:
    """Write the kf's state file (atomic)."""
    counters = {name: {'fused': b.fused, 'rejected': b.rejected, 'last_stamp': b.last_stamp,
                       'published_stamp': b.published_stamp} for name, b in books.items()}
    payload = kf_payload(beliefs, counters)
    payload['books'] = to_json({name: {
        'last_reason': b.last_reason,
        'seen': np.array(sorted(b.seen), dtype=np.int64),
        'last_status': None if b.last_status is None else {
            'level': b.last_status[0], 'message': b.last_status[1],
            'values': [list(kv) for kv in b.last_status[2]]},
    } for name, b in books.items()}, 'kf.books')
    write_state(path, KF_KIND, mission_sha256, payload)


def _read_books(reader: StateReader, names) -> Dict[str, dict]:
    books = reader.sub('books')
    if sorted(books.tree) != sorted(names):
        raise StateError(f'{books.where}: targets {sorted(books.tree)}, the mission has '
                         f'{sorted(names)}')
    out = {}
    for name in names:
        sub = books.sub(name)
        status = None
        if not sub.is_null('last_status'):
            st = sub.sub('last_status')
            values = []
            for k, pair in enumerate(st.items('values')):
                if not (isinstance(pair, list) and len(pair) == 2 and
                        all(isinstance(v, str) for v in pair)):
                    raise StateError(f'{st.path("values")}[{k}]: expected [key, value] strings')
                values.append((pair[0], pair[1]))
            status = (st.integer('level', 0, 3), st.text('message'), values)
        out[name] = {'last_reason': sub.text('last_reason'),
                     'seen': {int(v) for v in sub.array('seen', (None,), dtype='int64')},
                     'last_status': status}
    return out


def load(path: str, mission_sha256: str, beliefs) -> Optional[Dict[str, TargetBook]]:
    """
    Restore `beliefs` from the state file and return the books; None if there is no file.

    :raises StateFileError: the file is refused; the beliefs are then unchanged.
    """
    names = list(beliefs)

    def restore(payload):
        books = _read_books(StateReader(payload, 'kf'), names)  # checked before any change
        counters = restore_kf(payload, beliefs, COUNTERS)
        return {name: TargetBook(fused=counters[name]['fused'],
                                 rejected=counters[name]['rejected'],
                                 last_reason=books[name]['last_reason'],
                                 last_stamp=counters[name]['last_stamp'],
                                 published_stamp=counters[name]['published_stamp'],
                                 seen=books[name]['seen'],
                                 last_status=books[name]['last_status'])
                for name in names}
    return read_state(path, KF_KIND, mission_sha256, restore=restore)
