"""SocketCAN backend pieces, by standard: frames (:mod:`.frame`), CANopen (:mod:`.canopen301`), the
CiA 402 drive profile (:mod:`.cia402`), the ATI F/T sensor (:mod:`.ati`), joint scaling
(:mod:`.scaling`), the bus plan, and the backend's master, set-up and devices."""
