"""Second DDS process for the loopback tests (run as a script, not collected by pytest).

usage: dds_peer.py listen DOMAIN TOPIC MSGTYPE N   -> prints N raw CDR payloads (hex) and the writer's user data
       dds_peer.py publish DOMAIN TOPIC RANGE_M N  -> publishes N sensor_msgs/Range, then waits for acks
       dds_peer.py tiers DOMAIN BAG SECONDS        -> publishes the first SECONDS of the bag's ranges, once
                                                      every pair topic has a subscriber
"""

import sys
import time

from cyclonedds.qos import Policy
from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication

from uwbledger.ros2 import msgs
from uwbledger.ros2.bridge import RawDataReader, Ros2Bridge, dds_topic, ros2_qos


def main() -> int:
    mode, domain, topic = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    bridge = Ros2Bridge(domain)
    # generous for 'tiers': reading the bag is slow on a loaded machine
    deadline = time.monotonic() + (60 if mode == "tiers" else 20)
    if mode == "listen":
        msgtype, n = sys.argv[4], int(sys.argv[5])
        reader = RawDataReader(bridge.participant, bridge._topic(topic, msgtype), qos=ros2_qos(msgtype))
        pubs = BuiltinDataReader(bridge.participant, BuiltinTopicDcpsPublication)
        print("READY", flush=True)
        got = 0
        seen_userdata = False
        while got < n and time.monotonic() < deadline:
            for raw in reader.take_raw():
                print("DATA", raw.hex(), flush=True)
                got += 1
            if not seen_userdata:
                for p in pubs.take(N=20):
                    if getattr(p, "topic_name", "") == dds_topic(topic):
                        try:
                            data = p.qos[Policy.Userdata].data
                        except KeyError:
                            data = b""
                        print("USERDATA", p.type_name, data.decode(errors="replace"), flush=True)
                        seen_userdata = True
            time.sleep(0.01)
        return 0 if got >= n else 1
    if mode == "publish":
        rng, n = float(sys.argv[4]), int(sys.argv[5])
        w = bridge.writer(topic, msgs.RANGE)
        while not w.get_matched_subscriptions() and time.monotonic() < deadline:
            time.sleep(0.02)
        for k in range(n):
            bridge.publish(topic, msgs.RANGE, msgs.range_msg(100.0 + k, "uwb", rng + k))
            time.sleep(0.02)
        w.wait_for_acks(2_000_000_000)
        time.sleep(0.3)
        return 0
    if mode == "tiers":
        from uwbledger.io.bags import read_bag

        rec = read_bag(topic)  # the TOPIC argument is the bag path here
        secs = float(sys.argv[4])
        t0 = rec.t_start
        writers = {p: bridge.writer(f"/uwb/tof/n_{p[0]}/n_{p[1]}/distance", msgs.RANGE) for p in rec.ranges}
        while not all(w.get_matched_subscriptions() for w in writers.values()) and time.monotonic() < deadline:
            time.sleep(0.02)
        samples = sorted((float(t), p, float(r)) for p, (ts, rs) in rec.ranges.items() for t, r in zip(ts, rs)
                         if t < t0 + secs)
        for k, (t, p, r) in enumerate(samples):
            bridge.publish(f"/uwb/tof/n_{p[0]}/n_{p[1]}/distance", msgs.RANGE, msgs.range_msg(t, f"n_{p[0]}", r))
            if k % 50 == 49:
                time.sleep(0.01)
        bridge.flush()
        print("SENT", len(samples), flush=True)
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
