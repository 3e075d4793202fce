"""Public constants of the environment: customer status codes and the depot node."""

# Customer status codes (public, stable). Stored as int32 in `State.status`.
HIDDEN = 0  # a dynamic request not yet revealed (reveal time > now)
PENDING = 1  # revealed and waiting for a vehicle
SERVED = 2  # visited by its due time: +price
LATE = 3  # visited after its due time: -penalty
EXPIRED = 4  # never visited in time (due passed while pending, or left at the end): -penalty
ABSENT = 5  # padding: a customer slot beyond the instance's own size n (never part of it)

STATUS_NAMES = ("hidden", "pending", "served", "late", "expired", "absent")

DEPOT = 0  # node 0 is the depot; customers are nodes 1..N
