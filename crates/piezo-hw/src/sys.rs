//! Linux plumbing: pseudo-terminals as [`TimeoutStream`]s, the real-time
//! set-up of a thread (`SCHED_FIFO`, `mlockall`, CPU affinity), and the
//! high-resolution waits of the loop: [`monotonic_ns`], [`sleep_until_ns`]
//! (`clock_nanosleep` with `TIMER_ABSTIME` on `CLOCK_MONOTONIC`) and
//! [`wait_readable`] (`ppoll`). None of them depends on the kernel's tick:
//! socket timeouts (`SO_RCVTIMEO`) do, and on a 250 Hz kernel a 0.7 ms
//! receive timeout returns after 4-8 ms.

use crate::transport::TimeoutStream;
use std::io::{self, Read, Write};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::time::Duration;

/// A file descriptor (pty master or slave, serial device) read with
/// `poll` timeouts.
#[derive(Debug)]
pub struct FdStream {
    fd: OwnedFd,
    read_timeout: Option<Duration>,
}

fn cvt(r: libc::c_int) -> io::Result<libc::c_int> {
    if r < 0 {
        Err(io::Error::last_os_error())
    } else {
        Ok(r)
    }
}

/// Put the terminal `fd` in raw mode (no echo, no line editing, 8 bits).
fn make_raw(fd: RawFd) -> io::Result<()> {
    // SAFETY: termios is plain data; tcgetattr fills it, tcsetattr reads it.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        cvt(libc::tcgetattr(fd, &mut t))?;
        libc::cfmakeraw(&mut t);
        cvt(libc::tcsetattr(fd, libc::TCSANOW, &t))?;
    }
    Ok(())
}

impl FdStream {
    /// Open a terminal device (e.g. the slave `/dev/pts/N` of a pty) read-write
    /// in raw mode.
    ///
    /// # Errors
    /// The device cannot be opened or configured.
    pub fn open_tty(path: &str) -> io::Result<FdStream> {
        let c = std::ffi::CString::new(path).map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "NUL in path"))?;
        // SAFETY: c is a valid NUL-terminated string; the fd is owned below.
        let fd = cvt(unsafe { libc::open(c.as_ptr(), libc::O_RDWR | libc::O_NOCTTY | libc::O_CLOEXEC) })?;
        // SAFETY: fd was just opened and is owned by nobody else.
        let fd = unsafe { OwnedFd::from_raw_fd(fd) };
        make_raw(fd.as_raw_fd())?;
        Ok(FdStream { fd, read_timeout: None })
    }

    /// A new pseudo-terminal in raw mode: returns the master stream, the
    /// slave's descriptor (keep it open so the master never reads EIO when
    /// no client is connected) and the slave's path.
    ///
    /// # Errors
    /// `openpty` failed.
    pub fn openpty() -> io::Result<(FdStream, OwnedFd, String)> {
        let mut master: libc::c_int = -1;
        let mut slave: libc::c_int = -1;
        let mut name = [0 as libc::c_char; 128];
        // SAFETY: the out-pointers are valid; name has room for a pts path.
        cvt(unsafe { libc::openpty(&mut master, &mut slave, name.as_mut_ptr(), std::ptr::null(), std::ptr::null()) })?;
        // SAFETY: both fds were just created by openpty and are ours.
        let (m, s) = unsafe { (OwnedFd::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) };
        make_raw(s.as_raw_fd())?;
        // SAFETY: openpty wrote a NUL-terminated path into name.
        let path = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) }.to_string_lossy().into_owned();
        Ok((FdStream { fd: m, read_timeout: None }, s, path))
    }
}

/// The current time of `CLOCK_MONOTONIC`, ns (the clock `std::time::Instant` uses on Linux).
pub fn monotonic_ns() -> u64 {
    let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: t is a valid timespec to write into.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut t) };
    (t.tv_sec as u64).saturating_mul(1_000_000_000).saturating_add(t.tv_nsec as u64)
}

/// Sleep until `CLOCK_MONOTONIC` reads `t_ns` (absolute: `clock_nanosleep`
/// with `TIMER_ABSTIME`, so a periodic schedule does not drift and a wake-up
/// is not rounded to the kernel's tick). Returns at once if `t_ns` has passed;
/// a signal does not shorten the sleep.
pub fn sleep_until_ns(t_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (t_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (t_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: ts is a valid timespec; the remainder pointer may be null with TIMER_ABSTIME.
        let r = unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, std::ptr::null_mut()) };
        if r != libc::EINTR {
            return;
        }
    }
}

fn timespec(t: Duration) -> libc::timespec {
    libc::timespec {
        tv_sec: t.as_secs().min(i32::MAX as u64) as libc::time_t,
        tv_nsec: libc::c_long::from(t.subsec_nanos() as i32),
    }
}

/// Wait until `fd` is readable (or has hung up or failed: the next read
/// says which), at most `timeout` (`None`: forever). `ppoll` with a
/// high-resolution timeout: it returns within microseconds of the deadline,
/// not at the next kernel tick. `Ok(false)`: the timeout passed.
///
/// # Errors
/// `ppoll` failed (other than by a signal, which counts as a timeout).
pub fn wait_readable(fd: RawFd, timeout: Option<Duration>) -> io::Result<bool> {
    let mut pfd = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
    let ts = timeout.map(timespec);
    let tsp = ts.as_ref().map_or(std::ptr::null(), |t| t as *const libc::timespec);
    // SAFETY: pfd is a valid pollfd array of length 1; tsp is null or points to ts.
    let r = unsafe { libc::ppoll(&mut pfd, 1, tsp, std::ptr::null()) };
    if r < 0 {
        let e = io::Error::last_os_error();
        return if e.kind() == io::ErrorKind::Interrupted { Ok(false) } else { Err(e) };
    }
    Ok(r > 0)
}

/// Read what a socket holds without blocking (`recv` with `MSG_DONTWAIT`):
/// `WouldBlock` if nothing is there.
///
/// # Errors
/// The socket's error (`WouldBlock` when empty).
pub fn recv_nonblocking(fd: RawFd, buf: &mut [u8]) -> io::Result<usize> {
    // SAFETY: buf is valid for buf.len() bytes.
    let n = unsafe { libc::recv(fd, buf.as_mut_ptr().cast(), buf.len(), libc::MSG_DONTWAIT) };
    if n < 0 {
        Err(io::Error::last_os_error())
    } else {
        Ok(n as usize)
    }
}

impl Read for FdStream {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if !wait_readable(self.fd.as_raw_fd(), self.read_timeout)? {
            return Err(io::Error::new(io::ErrorKind::TimedOut, "read timed out"));
        }
        // SAFETY: buf is valid for buf.len() bytes.
        let n = unsafe { libc::read(self.fd.as_raw_fd(), buf.as_mut_ptr().cast(), buf.len()) };
        if n < 0 {
            let e = io::Error::last_os_error();
            // A pty master reads EIO while no slave is open: the peer is gone.
            if e.raw_os_error() == Some(libc::EIO) {
                return Ok(0);
            }
            return Err(e);
        }
        Ok(n as usize)
    }
}

impl Write for FdStream {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        // SAFETY: buf is valid for buf.len() bytes.
        let n = unsafe { libc::write(self.fd.as_raw_fd(), buf.as_ptr().cast(), buf.len()) };
        if n < 0 {
            Err(io::Error::last_os_error())
        } else {
            Ok(n as usize)
        }
    }
    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

impl TimeoutStream for FdStream {
    fn set_read_timeout(&mut self, timeout: Option<Duration>) -> io::Result<()> {
        self.read_timeout = timeout;
        Ok(())
    }
    fn read_within(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        self.read_timeout = Some(timeout);
        self.read(buf)
    }
    fn set_write_timeout(&mut self, _timeout: Option<Duration>) -> io::Result<()> {
        Ok(())
    }
}

/// What [`realtime_setup`] achieved; each field is `Err(reason)` when not permitted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RtSetup {
    /// `SCHED_FIFO` at the given priority.
    pub fifo: Result<i32, String>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
    pub mlock: Result<(), String>,
    /// Pinned to this CPU.
    pub affinity: Option<Result<usize, String>>,
}

impl RtSetup {
    /// Whether everything asked for worked.
    pub fn full(&self) -> bool {
        self.fifo.is_ok() && self.mlock.is_ok() && !matches!(self.affinity, Some(Err(_)))
    }

    /// One warning line per failed step.
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        if let Err(e) = &self.fifo {
            w.push(format!(
                "warning: SCHED_FIFO not permitted ({e}); running with the normal scheduler, expect more jitter"
            ));
        }
        if let Err(e) = &self.mlock {
            w.push(format!("warning: mlockall not permitted ({e}); page faults may delay the loop"));
        }
        if let Some(Err(e)) = &self.affinity {
            w.push(format!("warning: CPU affinity not set ({e})"));
        }
        w
    }
}

/// Try to make the calling thread real-time: `SCHED_FIFO` at `priority`,
/// lock all memory, pin to `cpu`. Never fails: what did not work is reported.
pub fn realtime_setup(priority: i32, cpu: Option<usize>) -> RtSetup {
    // SAFETY: sched_param is plain data; the calls take pointers to our locals.
    let fifo = unsafe {
        let p = libc::sched_param { sched_priority: priority };
        if libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) == 0 {
            Ok(priority)
        } else {
            Err(io::Error::last_os_error().to_string())
        }
    };
    // SAFETY: mlockall has no memory-safety preconditions.
    let mlock = if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error().to_string())
    };
    let affinity = cpu.map(|c| {
        if c >= libc::CPU_SETSIZE as usize {
            return Err(format!("CPU {c} out of range"));
        }
        // SAFETY: cpu_set_t is plain data, CPU_SET stays in bounds (checked above).
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(c, &mut set);
            if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0 {
                Ok(c)
            } else {
                Err(io::Error::last_os_error().to_string())
            }
        }
    });
    RtSetup { fifo, mlock, affinity }
}
