//! Print the bus-load table of `docs/protocol.md`:
//! `cargo run -p piezo-hw --example busload_table`.

use piezo_hw::busload::{bus_load, check, LinkConfig, DEFAULT_LOAD_LIMIT};

fn main() {
    let links = [
        LinkConfig::ClassicCan { bitrate: 1_000_000 },
        LinkConfig::CanFd { arbitration_bitrate: 1_000_000, data_bitrate: 5_000_000 },
        LinkConfig::Serial { baud: 3_000_000 },
    ];
    let rates = [1_000.0, 2_000.0, 5_000.0, 10_000.0, 20_000.0];
    print!("| link | cycle time | max loop |");
    for r in rates {
        print!(" {} kHz |", r / 1000.0);
    }
    println!();
    println!("|---|---|---|---|---|---|---|---|");
    for link in &links {
        let Ok(base) = bus_load(link, 1.0) else {
            continue;
        };
        print!("| {link} | {:.1} us | {:.0} Hz |", base.cycle_time_s * 1e6, base.max_loop_hz);
        for r in rates {
            match check(link, r, DEFAULT_LOAD_LIMIT) {
                Ok(l) => print!(" {:.1} % |", l.load * 100.0),
                Err(_) => match bus_load(link, r) {
                    Ok(l) if l.load < 1.0 => print!(" **{:.2} % refused** |", l.load * 100.0),
                    Ok(l) => print!(" **{:.1} % refused** |", l.load * 100.0),
                    Err(e) => print!(" {e} |"),
                },
            }
        }
        println!();
    }
}
