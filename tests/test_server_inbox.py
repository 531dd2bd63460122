"""The robot inbox without Zenoh: admission at the payload and scan-rate limits, the latest-only scan slot (a
replaced scan counts as dropped), the bounded queue and rejection queue, the order inputs are taken in, release to
another instance, and the counters."""

from fieldloc.service.server.inbox import Chore, Inbox, Limits
from fieldloc.service.transport.contract import ErrorRecord, Input


def inbox(max_payload_bytes=100, max_scan_rate=0.0, size=3) -> Inbox:
    return Inbox("r", Limits(max_payload_bytes, max_scan_rate, size))


def test_limits_from_the_config_section():
    from fieldloc.service.config import Config

    service = Config.model_validate({"service": {"max_payload_bytes": 7, "max_scan_rate": 3, "inbox": 5}}).service
    assert Limits.of(service) == Limits(7, 3.0, 5)


def test_a_payload_over_the_limit_is_rejected_and_answered():
    box = inbox(max_payload_bytes=10)
    assert not box.offer(Input.SCAN, b"x" * 11, 1.0)
    assert not box.offer(Input.LANDMARKS, b"x" * 11, 1.0)
    assert box.offer(Input.LANDMARKS, b"x" * 10, 1.0)  # at the limit: kept
    c = box.counts
    assert (c["scans_received"], c["scans_rejected"], c["messages_rejected"]) == (1, 1, 1)
    assert box.rejected == {"PAYLOAD_TOO_LARGE": 2}
    kind, (rejected_kind, error), _ = box.take()
    assert kind == Chore.REJECTED and rejected_kind == Input.SCAN
    assert error == ErrorRecord("PAYLOAD_TOO_LARGE",
                                "r/scan: 11 bytes, limit 10 (config service.max_payload_bytes)")
    assert box.take()[:2] == (Chore.REJECTED, (Input.LANDMARKS, ErrorRecord(
        "PAYLOAD_TOO_LARGE", "r/landmarks: 11 bytes, limit 10 (config service.max_payload_bytes)")))
    assert box.take() == (Input.LANDMARKS, b"x" * 10, 1.0) and not box.pending()


def test_scans_beyond_the_rate_are_rate_limited_within_one_second():
    box = inbox(max_scan_rate=2)
    assert box.offer(Input.SCAN, b"a", 10.0) and box.offer(Input.SCAN, b"b", 10.5)
    assert not box.offer(Input.SCAN, b"c", 10.9)
    assert box.rejected == {"RATE_LIMITED": 1} and box.counts["scans_rejected"] == 1
    assert box.offer(Input.SCAN, b"d", 11.0)  # the scan of 10.0 is a second old: out of the window
    error = box.take()[1][1]
    assert error.message == "r/scan: more than 2 scans within 1 s (config service.max_scan_rate)"


def test_a_newer_scan_replaces_the_one_in_the_slot_counted_as_dropped():
    box = inbox()
    for k, t in enumerate((1.0, 1.1, 1.2)):
        assert box.offer(Input.SCAN, bytes([k]), t)
    assert box.counts["scans_received"] == 3 and box.counts["scans_dropped"] == 2
    assert box.take() == (Input.SCAN, b"\x02", 1.2) and not box.pending()


def test_a_full_inbox_drops_messages_and_counts_them():
    box = inbox(size=2)
    assert box.offer(Input.INITIALPOSE, b"p", 1.0) and box.offer(Input.LANDMARKS, b"l", 1.0)
    assert not box.offer(Input.LANDMARKS, b"l2", 1.0)
    assert box.counts["messages_dropped"] == 1 and box.counts["messages_rejected"] == 0
    assert box.offer(Input.SCAN, b"s", 1.0)  # the scan slot is not the inbox
    assert [box.take()[0] for _ in range(3)] == [Input.INITIALPOSE, Input.LANDMARKS, Input.SCAN]


def test_the_rejections_to_answer_are_bounded_by_the_inbox_size():
    box = inbox(max_payload_bytes=1, size=2)
    for k in range(3):
        box.offer(Input.LANDMARKS, bytes(2 + k), 1.0)
    assert box.counts["messages_rejected"] == 3 and box.rejected == {"PAYLOAD_TOO_LARGE": 3}
    answered = [box.take()[1][1].message for _ in range(2)]
    assert [m.split(":")[1] for m in answered] == [" 3 bytes, limit 1 (config service.max_payload_bytes)",
                                                   " 4 bytes, limit 1 (config service.max_payload_bytes)"]
    assert not box.pending()  # the oldest went unanswered


def test_take_answers_rejections_then_messages_then_the_scan():
    box = inbox(max_payload_bytes=4)
    box.offer(Input.SCAN, b"scan", 1.0)
    box.offer(Input.INITIALPOSE, b"pose", 1.0)
    box.offer(Input.LANDMARKS, b"too large", 1.0)
    box.push(Input.RESUME, b"kept", 2.0, first=True)
    assert [box.take()[0] for _ in range(4)] == [Chore.REJECTED, Input.RESUME, Input.INITIALPOSE, Input.SCAN]


def test_release_keeps_only_relocalise_requests():
    box = inbox()
    query = object()  # a Zenoh query: not measured, answered where it was asked
    box.offer(Input.SCAN, b"s", 1.0)
    box.offer(Input.INITIALPOSE, b"p", 1.0)
    assert box.offer(Input.RELOCALIZE, query, 1.0)
    box.release()
    assert box.take() == (Input.RELOCALIZE, query, 1.0) and not box.pending()


def test_last_input_follows_the_robots_own_messages_only():
    box = inbox()
    box.offer(Input.LANDMARKS, b"l", 5.0)
    box.offer(Input.RESUME, b"kept", 9.0)  # the service's own: the robot did not speak
    box.push(Chore.FREE, b"", 9.0)
    assert box.last_input == 5.0


def test_reset_counts_keeps_the_keys_in_order():
    box = inbox(max_payload_bytes=1)
    box.offer(Input.SCAN, b"ss", 1.0)
    box.count_failure(Input.INITIALPOSE)
    box.reset_counts()
    assert list(box.counts) == ["scans_received", "scans_processed", "scans_dropped", "scans_rejected",
                                "messages_rejected", "messages_dropped", "state_log_failures", "match_fallbacks"]
    assert not any(box.counts.values()) and not box.rejected
