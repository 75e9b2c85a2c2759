//! SocketCAN transport over `vcan0`. Needs the `socketcan` feature and a
//! vcan interface (`ip link add dev vcan0 type vcan && ip link set up vcan0`),
//! which CI machines may lack, hence `#[ignore]`:
//! `cargo test -p piezo-hw --features socketcan -- --ignored`.
#![cfg(all(feature = "socketcan", target_os = "linux"))]
#![allow(clippy::unwrap_used, clippy::panic)]

use piezo_hw::protocol::{Command, Msg, Setpoint};
use piezo_hw::transport::{SocketCanTransport, Transport, TransportError};
use std::time::Duration;

#[test]
#[ignore = "needs a vcan0 interface"]
fn command_over_vcan0() {
    let mut target = SocketCanTransport::open("vcan0", 1, false).unwrap();
    let mut rig = SocketCanTransport::open("vcan0", 1, false).unwrap();
    let cmd = Msg::Command(Command {
        seq: 5,
        setpoint: Setpoint::DacCode(1234),
        enable: true,
        safe_state: false,
        target_timestamp_us: 42,
    });
    target.send(&cmd).unwrap();
    assert_eq!(rig.recv(Duration::from_secs(1)).unwrap(), cmd);
    assert!(matches!(rig.recv(Duration::from_millis(20)), Err(TransportError::Timeout(_))));
}
