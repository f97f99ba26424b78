"""Validate JSON messages against a JSON Schema with the `jsonschema`
package (PyPI).

    python3 validate_jsonschema.py SCHEMA.json MESSAGES.jsonl

One message per line. The schema is checked first (draft 2020-12 unless it
names another with `$schema`). Prints `valid N` and exits 0 when every
message validates; otherwise prints `invalid LINE: MESSAGE` for each one
that does not and exits 1.
"""

import json
import sys

import jsonschema


def main():
    with open(sys.argv[1], encoding="utf-8") as f:
        schema = json.load(f)
    cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
    cls.check_schema(schema)
    validator = cls(schema)
    bad = 0
    count = 0
    with open(sys.argv[2], encoding="utf-8") as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            count += 1
            errors = sorted(validator.iter_errors(json.loads(line)), key=lambda e: list(e.path))
            for e in errors:
                bad += 1
                print(f"invalid {number}: {'/'.join(map(str, e.path))}: {e.message}", flush=True)
    if bad:
        sys.exit(1)
    print("valid", count, flush=True)


if __name__ == "__main__":
    main()
