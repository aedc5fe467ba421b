//! [`Poller`]: wait until one of several sockets is readable, with a microsecond timeout.

use std::io;
use std::os::fd::RawFd;

use crate::CanLinux;

/// A fixed set of fds waited on with `ppoll(2)`; no allocation per wait.
pub struct Poller {
    fds: Vec<libc::pollfd>,
}

impl Poller {
    /// Waits on these sockets (at most 64).
    pub fn new(buses: &[&CanLinux]) -> Self {
        Self::from_fds(&buses.iter().map(|b| b.raw_fd()).collect::<Vec<_>>())
    }

    /// Waits on arbitrary readable fds (at most 64).
    pub fn from_fds(fds: &[RawFd]) -> Self {
        Poller {
            fds: fds
                .iter()
                .take(64)
                .map(|&fd| libc::pollfd {
                    fd,
                    events: libc::POLLIN,
                    revents: 0,
                })
                .collect(),
        }
    }

    /// Blocks at most `timeout_us` microseconds (0 = just check) until a socket is readable.
    /// Returns a bit mask of the readable sockets, in the order given (0: timeout or signal).
    pub fn wait(&mut self, timeout_us: u64) -> io::Result<u64> {
        let ts = libc::timespec {
            tv_sec: (timeout_us / 1_000_000) as libc::time_t,
            tv_nsec: ((timeout_us % 1_000_000) * 1000) as libc::c_long,
        };
        // SAFETY: `fds` is a valid array of `len` pollfds; `ts` outlives the call.
        let r = unsafe {
            libc::ppoll(
                self.fds.as_mut_ptr(),
                self.fds.len() as libc::nfds_t,
                &ts,
                std::ptr::null(),
            )
        };
        if r < 0 {
            let e = io::Error::last_os_error();
            return if e.raw_os_error() == Some(libc::EINTR) {
                Ok(0)
            } else {
                Err(e)
            };
        }
        let mut mask = 0u64;
        for (i, p) in self.fds.iter().enumerate() {
            if p.revents & (libc::POLLIN | libc::POLLERR | libc::POLLHUP) != 0 {
                mask |= 1 << i;
            }
        }
        Ok(mask)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pipe_readiness_and_timeout() {
        let mut p = [0 as RawFd; 2];
        // SAFETY: valid array of two fds.
        assert_eq!(unsafe { libc::pipe(p.as_mut_ptr()) }, 0);
        let mut poller = Poller::from_fds(&[p[0]]);
        assert_eq!(poller.wait(200).unwrap(), 0, "nothing written yet");
        // SAFETY: writing one byte from a valid buffer to our pipe.
        assert_eq!(unsafe { libc::write(p[1], [1u8].as_ptr().cast(), 1) }, 1);
        assert_eq!(poller.wait(1_000_000).unwrap(), 1);
        // SAFETY: closing fds we opened.
        unsafe {
            libc::close(p[0]);
            libc::close(p[1]);
        }
    }
}
