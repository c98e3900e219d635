"""An independent reader of Yonder recordings for the tests: Python's `mcap` package (not the
Rust crate the recorder writes with). Reads every message it can, front to back, without
needing the footer (a SIGKILLed recorder leaves none), in file order (`log_time_order=True`
would sort, and so read everything before yielding anything), and prints one JSON object:

  {"messages": {topic: count}, "schemas": {topic: [schema name, schema encoding,
   message encoding]}, "monotonic": {topic: true|false}, "first_log_ns": {topic: ns},
   "summary_message_count": n or null, "error": text or null}

`summary_message_count` is the Statistics record of a finished file, read with the seeking
reader. Usage: python3 mcap_read.py FILE
"""
import json
import sys

from mcap.reader import NonSeekingReader, make_reader


def main(path):
    out = {"messages": {}, "schemas": {}, "monotonic": {}, "first_log_ns": {},
           "summary_message_count": None, "error": None}
    last = {}
    with open(path, "rb") as f:
        try:
            for schema, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                t = channel.topic
                out["messages"][t] = out["messages"].get(t, 0) + 1
                out["schemas"][t] = [schema.name if schema else "",
                                     schema.encoding if schema else "",
                                     channel.message_encoding]
                out["first_log_ns"].setdefault(t, message.log_time)
                ok = out["monotonic"].get(t, True) and message.log_time >= last.get(t, 0)
                out["monotonic"][t] = ok
                last[t] = message.log_time
                json.loads(message.data)
        except Exception as e:  # a torn last chunk ends the reading, as it must
            out["error"] = f"{type(e).__name__}: {e}"
    if out["error"] is None:
        with open(path, "rb") as f:
            stats = make_reader(f).get_summary().statistics
            out["summary_message_count"] = stats.message_count if stats else None
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1])
